"""ROS-free mathematics of constrained ILC: models, lifting, learning laws, QP solvers.

Import from the module that owns a concept (``core.models``, ``core.lifting``,
``core.deletion``, ``core.qp``, ``core.laws``, ``core.sparse``, ``core.learner``,
``core.trajectory``); ``docs/architecture.md`` says which owns what.
"""
