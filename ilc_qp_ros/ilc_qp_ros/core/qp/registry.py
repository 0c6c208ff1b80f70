"""The one registry of QP backends: name -> factory.

Each backend module registers itself when imported (``register_solver`` at its end), and
``core.qp`` imports every backend module, so the registry is complete as soon as anything
of ``core.qp`` is imported. Everything that chooses a backend by name goes through here:
the laws (``make_solver``), the ``auto`` backend's primary and fallback, the active-set
backend's seed, and the ILC node's ``solver`` parameter (its choices are ``solver_names()``).

To add a backend: write ``core/qp/<name>.py`` with a class implementing
``interface.QPSolver`` (accept only answers that pass ``active_set.verify``), end the module
with ``register_solver("<name>", TheClass)`` and import it in ``core/qp/__init__.py``.
"""

from __future__ import annotations

from typing import Any, Callable

from .interface import QPSetupError, QPSolver

__all__ = ["DEFAULT_SOLVER", "SOLVERS", "make_solver", "register_solver", "solver_names"]

#: The backend used wherever none is named (laws, learner, settings, design).
DEFAULT_SOLVER = "auto"

SOLVERS: dict[str, Callable[..., QPSolver]] = {}


def register_solver(name: str, factory: Callable[..., QPSolver]) -> None:
    """Make ``factory(**options)`` the backend called ``name``."""
    if not name or not isinstance(name, str):
        raise QPSetupError(f"register_solver: a backend needs a non-empty name, got {name!r}")
    if name in SOLVERS and SOLVERS[name] is not factory:
        raise QPSetupError(f"register_solver: a backend named {name!r} is already registered")
    SOLVERS[name] = factory


def solver_names() -> tuple[str, ...]:
    """The registered backend names: ``DEFAULT_SOLVER`` first, then in alphabetical order."""
    return tuple(sorted(SOLVERS, key=lambda k: (k != DEFAULT_SOLVER, k)))


def make_solver(name: str | QPSolver = DEFAULT_SOLVER, **options: Any) -> QPSolver:
    """A fresh backend by name (``solver_names()``), or an existing QPSolver passed through."""
    if not isinstance(name, str):
        if isinstance(name, QPSolver):
            if options:
                raise QPSetupError("make_solver: options apply to a backend name, not to a QPSolver instance")
            return name
        raise QPSetupError(f"make_solver: expected a solver name or a QPSolver, got {type(name).__name__}")
    try:
        factory = SOLVERS[name]
    except KeyError:
        raise QPSetupError(f"make_solver: unknown solver '{name}'; known: {', '.join(solver_names())}") from None
    return factory(**options)
