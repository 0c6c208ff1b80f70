"""Plants: a discrete state space whose inputs and outputs are split by role.

A :class:`Plant` names the control inputs u, the repeating disturbance inputs d, the
measured outputs y and the constrained plant signals z (e.g. the output of an actuator
lag).  :func:`actuated_plant` builds one from a continuous actuator in front of a
continuous plant, discretised together under ZOH (the paper's Section VII);
:func:`first_order_lag` is the actuator of the reference scenario.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .statespace import ModelError, StateSpace, block_matrix, c2d_zoh, channel_names, sample_time

__all__ = ["Plant", "first_order_lag", "actuated_plant"]


@dataclass(frozen=True, eq=False)
class Plant:
    """A discrete plant whose inputs and outputs are split by role.

    ``system`` inputs are ``[u (nu); d (nd)]`` -- u from the controller (or the ILC), d
    disturbances that repeat every trial; outputs are ``[y (ny); z (n_z)]`` -- y measured
    and tracked, z constrained plant signals (e.g. an actuator output, a state of the model).

    Eq. (18): the measured rows of D for u must be zero in feedback loops (a ZOH-sampled
    plant has no direct feedthrough).

    Attributes:
        system: discrete StateSpace.
        ny: number of measured outputs (the first ny rows); default all.
        nd: number of disturbance inputs (the last nd columns); default 0.
        z_names: names of the constrained plant outputs (rows ny..); default ``z[i]``.
        state_names: optional names of the states.
    """

    system: StateSpace
    ny: int = None  # type: ignore[assignment]  # None -> every output, in __post_init__
    nd: int = 0
    z_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.system, StateSpace) or not self.system.is_discrete:
            raise ModelError("Plant.system must be a discrete StateSpace (discretise with c2d_zoh)")
        q = self.system.n_outputs
        ny = q if self.ny is None else int(self.ny)
        if not 1 <= ny <= q:
            raise ModelError(f"Plant.ny={self.ny} must be in 1..{q} (the system has {q} outputs)")
        nd = int(self.nd)
        if not 0 <= nd < self.system.n_inputs:
            raise ModelError(f"Plant.nd={self.nd} must leave at least one control input "
                             f"(system has {self.system.n_inputs} inputs)")
        nz = q - ny
        names = tuple(self.z_names) if self.z_names else channel_names("z", nz) if nz else ()
        if len(names) != nz:
            raise ModelError(f"Plant.z_names has {len(names)} names for {nz} constrained outputs")
        if self.state_names and len(self.state_names) != self.system.n_states:
            raise ModelError(f"Plant.state_names has {len(self.state_names)} names for "
                             f"{self.system.n_states} states")
        object.__setattr__(self, "ny", ny)
        object.__setattr__(self, "nd", nd)
        object.__setattr__(self, "z_names", names)
        object.__setattr__(self, "state_names", tuple(self.state_names))

    @property
    def nu(self) -> int:
        return self.system.n_inputs - self.nd

    @property
    def nz(self) -> int:
        return self.system.n_outputs - self.ny

    @property
    def dt(self) -> float:
        return float(self.system.dt)  # type: ignore[arg-type]

    def parts(self) -> dict[str, np.ndarray]:
        """The blocks Ap, Bu, Bd, Cy, Dyu, Dyd, Cz, Dzu, Dzd."""
        s, ny, nu = self.system, self.ny, self.nu
        return dict(Ap=s.A, Bu=s.B[:, :nu], Bd=s.B[:, nu:], Cy=s.C[:ny], Dyu=s.D[:ny, :nu],
                    Dyd=s.D[:ny, nu:], Cz=s.C[ny:], Dzu=s.D[ny:, :nu], Dzd=s.D[ny:, nu:])


def as_plant(plant: StateSpace | Plant) -> Plant:
    """``plant`` as a :class:`Plant` (a bare StateSpace: every output measured, no disturbance)."""
    if isinstance(plant, Plant):
        return plant
    if isinstance(plant, StateSpace):
        return Plant(plant)
    raise ModelError(f"plant must be a StateSpace or a Plant, got {type(plant).__name__}")


def first_order_lag(tau: float, n: int = 1) -> StateSpace:
    """Continuous first-order lag ``tau u' = w - u`` (n identical channels), output u = state."""
    tau = sample_time(tau, "tau")
    I = np.eye(int(n))
    return StateSpace(-I / tau, I / tau, I, None, None)


def actuated_plant(plant: StateSpace, actuator: StateSpace, T: float, *,
                   input_disturbance: bool = False,
                   z_names: Sequence[str] | None = None,
                   state_names: Sequence[str] = ()) -> Plant:
    """A continuous actuator in front of a continuous plant, discretised together under ZOH.

    The paper's Section VII: the digital controller output w is held by the D/A, an analog
    actuator (e.g. :func:`first_order_lag`) produces the limited signal u, and u drives the
    plant.  Both are discretised as one system at ``T``, so u at the sample times is exact
    and is a *state* of the sampled model (for a strictly proper actuator).

    State order ``[x_plant; x_actuator]``.  Inputs ``[w; d]`` (d = a torque-like disturbance
    added to the actuator output, present when ``input_disturbance``); outputs
    ``[y (plant outputs); u (actuator outputs)]`` -- y measured, u constrained.

    Args:
        plant: continuous, inputs = actuator outputs.
        actuator: continuous.
        T: sample period (s).
        input_disturbance: add disturbance inputs (one per actuator output) at the plant input.
        z_names: names of the actuator outputs (default ``u``).
    """
    if plant.is_discrete or actuator.is_discrete:
        raise ModelError("actuated_plant: plant and actuator must be continuous (dt None)")
    if actuator.n_outputs != plant.n_inputs:
        raise ModelError(f"actuated_plant: actuator has {actuator.n_outputs} outputs, plant has "
                         f"{plant.n_inputs} inputs")
    np_, na, nu = plant.n_states, actuator.n_states, plant.n_inputs
    nd = nu if input_disturbance else 0
    # u = Ca xa + Da w ; plant input = u + d
    A = block_matrix([plant.A, plant.B @ actuator.C], [np.zeros((na, np_)), actuator.A])
    B = np.vstack([np.hstack([plant.B @ actuator.D, plant.B if nd else np.zeros((np_, 0))]),
                   np.hstack([actuator.B, np.zeros((na, nd))])])
    Cy = np.hstack([plant.C, plant.D @ actuator.C])
    Cu = np.hstack([np.zeros((nu, np_)), actuator.C])
    Dy = np.hstack([plant.D @ actuator.D, plant.D if nd else np.zeros((plant.n_outputs, 0))])
    Du = np.hstack([actuator.D, np.zeros((nu, nd))])
    cont = StateSpace(A, B, np.vstack([Cy, Cu]), np.vstack([Dy, Du]), None)
    names = tuple(z_names) if z_names is not None else channel_names("u", nu)
    return Plant(c2d_zoh(cont, T), ny=plant.n_outputs, nd=nd, z_names=names,
                 state_names=tuple(state_names))
