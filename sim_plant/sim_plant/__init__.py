"""sim_plant: a simulated robot (one link, or an n-link arm) under digital feedback control with
saturating actuators.

The stand-in for hardware in ilc_qp_ros: continuous-time dynamics integrated
between samples, a digital controller with a zero-order hold, and an actuator
that cannot exceed its torque limits at any instant.

- :mod:`sim_plant.physics` (ROS-free): :func:`simulate_trial`, :class:`Plant`,
  :class:`TrialResult`.
- :mod:`sim_plant.params` (ROS-free): :class:`PlantParams`, :func:`load_yaml`.
- :mod:`sim_plant.arm` (ROS-free): the n-link planar arm (:class:`~sim_plant.arm.ArmParams`,
  :func:`~sim_plant.arm.simulate_arm`, :func:`~sim_plant.arm.linearise`); a parameter file
  with ``links`` >= 1 selects it (:func:`~sim_plant.arm.load_params`).
- :mod:`sim_plant.node`: the ROS 2 node ``sim_plant_node`` (imports rclpy; not
  imported here).
"""

from .params import CONTROLLERS, INTEGRATORS, ParameterError, ParamSpec, PlantParams, load_yaml, param_specs
from .physics import (
    IntersampleRecord,
    InvalidReferenceError,
    Plant,
    TrialResult,
    check_reference,
    simulate_trial,
)

__all__ = [
    "CONTROLLERS",
    "INTEGRATORS",
    "IntersampleRecord",
    "InvalidReferenceError",
    "ParamSpec",
    "ParameterError",
    "Plant",
    "PlantParams",
    "TrialResult",
    "check_reference",
    "load_yaml",
    "param_specs",
    "simulate_trial",
]
