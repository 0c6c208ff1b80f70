"""The closed loops of the paper, each one :class:`ClosedLoop` ready for lifting.

Every loop has inputs ``[r; disturbances]`` and outputs ``[y; z]``, y the tracked output and
z every constrained signal:

* :func:`plant_input_loop` -- Section IV, the ILC drives the plant input directly;
* :func:`unity_feedback_loop` -- Eqs. (22)-(24), z = controller output (Eqs. 25-27);
* :func:`filtered_feedback_loop` -- Eqs. (30)-(31);
* :func:`observer_feedback_loop` -- Eqs. (32)-(40);
* :func:`with_rate_outputs` -- append the rate of constrained signals as further z.

Sample alignment of the constrained signals (used by :func:`ilc_qp_ros.core.lifting.lift`):
each z channel carries an *offset* in ``ClosedLoop.z_offsets``.  With the reference
samples r(0..p-1) of one trial,

* offset 1 (z has no direct feedthrough from r): the lifted rows are z(1..p), exactly the
  convention of y in Eq. (3).  z(0) is fixed by the reset state, z(p) is the value at the
  end of the trial (the actuator torque at t = pT in the reference scenario);
* offset 0 (z depends on r(k) within the same sample, e.g. u = Dc a + ... with Dc != 0,
  or the plant input itself in Section IV): the lifted rows are z(0..p-1), i.e. every
  sample of the signal that is actually applied during the trial (the lower-triangular
  Pc of Eq. 25 with Dc on its diagonal).

The default offset is chosen from the D matrix: 0 if the row of D for r is non-zero, else 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .controllers import unity_filter
from .plant import Plant, as_plant
from .statespace import ModelError, StateSpace, as_matrix, block_matrix, channel_names, frozen_array, same_dt

__all__ = [
    "ClosedLoop",
    "plant_input_loop",
    "unity_feedback_loop",
    "filtered_feedback_loop",
    "observer_feedback_loop",
    "with_rate_outputs",
]


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """One closed loop as one discrete system, ready for :func:`ilc_qp_ros.core.lifting.lift`.

    ``system`` inputs: ``[r (m); disturbances (n_disturbances)]``; outputs:
    ``[y (ny) tracked; z (nz) constrained]``.

    Attributes:
        system: discrete StateSpace.
        ny, nz: tracked and constrained output counts.
        z_names: one name per constrained signal.
        n_disturbances: trailing disturbance inputs (repeating every trial).
        z_offsets: per z channel, 1 -> lifted rows are z(1..p), 0 -> z(0..p-1) (see the
            module docstring).  None: 0 where the row of D for r is non-zero, else 1.
        disturbance_names, state_names: labels (optional).
        r0_to_x0: (n, m) or None. A reset whose state depends on the first reference
            sample (x(0) = x0 + r0_to_x0 @ r(0)), e.g. a PD controller reset with e(-1) = e(0).
        description: one line saying which loop this is.
    """

    system: StateSpace
    ny: int
    nz: int
    z_names: tuple[str, ...]
    n_disturbances: int = 0
    z_offsets: tuple[int, ...] = None  # type: ignore[assignment]  # None -> from D, in __post_init__
    disturbance_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    r0_to_x0: np.ndarray | None = field(default=None, repr=False)
    description: str = ""

    def __post_init__(self) -> None:
        s = self.system
        if not isinstance(s, StateSpace) or not s.is_discrete:
            raise ModelError("ClosedLoop.system must be a discrete StateSpace")
        ny, nz, nd = int(self.ny), int(self.nz), int(self.n_disturbances)
        if ny < 1 or nz < 0 or ny + nz != s.n_outputs:
            raise ModelError(f"ClosedLoop: ny={self.ny} + nz={self.nz} must equal the {s.n_outputs} "
                             "system outputs, with ny >= 1")
        if not 0 <= nd < s.n_inputs:
            raise ModelError(f"ClosedLoop: n_disturbances={nd} leaves no reference input "
                             f"({s.n_inputs} inputs)")
        names = tuple(self.z_names)
        if len(names) != nz:
            raise ModelError(f"ClosedLoop: {len(names)} z_names for {nz} constrained outputs")
        m = s.n_inputs - nd
        Dzr = s.D[ny:, :m]
        if self.z_offsets is None:
            offs = tuple(0 if np.any(Dzr[i] != 0.0) else 1 for i in range(nz))
        else:
            offs = tuple(int(o) for o in self.z_offsets)
            if len(offs) != nz or any(o not in (0, 1) for o in offs):
                raise ModelError(f"ClosedLoop: z_offsets {self.z_offsets} must be {nz} values in (0, 1)")
            for i, o in enumerate(offs):
                if o == 1 and np.any(Dzr[i] != 0.0):
                    raise ModelError(f"ClosedLoop: z channel {names[i]!r} has feedthrough from r, "
                                     "so its offset must be 0 (rows z(0..p-1))")
        if self.disturbance_names and len(self.disturbance_names) != nd:
            raise ModelError("ClosedLoop: disturbance_names must have n_disturbances entries")
        if self.state_names and len(self.state_names) != s.n_states:
            raise ModelError("ClosedLoop: state_names must have one name per state")
        G = None
        if self.r0_to_x0 is not None:
            G = frozen_array(as_matrix(self.r0_to_x0, "r0_to_x0", (s.n_states, m)))
        object.__setattr__(self, "ny", ny)
        object.__setattr__(self, "nz", nz)
        object.__setattr__(self, "n_disturbances", nd)
        object.__setattr__(self, "z_names", names)
        object.__setattr__(self, "z_offsets", offs)
        object.__setattr__(self, "disturbance_names", tuple(self.disturbance_names))
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "r0_to_x0", G)

    @property
    def m(self) -> int:
        """Reference channels."""
        return self.system.n_inputs - self.n_disturbances

    @property
    def n_states(self) -> int:
        return self.system.n_states

    @property
    def dt(self) -> float:
        return float(self.system.dt)  # type: ignore[arg-type]

    @property
    def y_system(self) -> StateSpace:
        """The map r -> y."""
        return self.system.select(inputs=list(range(self.m)), outputs=list(range(self.ny)))

    @property
    def z_system(self) -> StateSpace:
        """The map r -> z (needs nz >= 1)."""
        if self.nz == 0:
            raise ModelError("ClosedLoop.z_system: the loop has no constrained output")
        return self.system.select(inputs=list(range(self.m)),
                                  outputs=list(range(self.ny, self.ny + self.nz)))

    def z_index(self, name: str) -> int:
        """Index of the constrained signal ``name`` among the z outputs."""
        try:
            return self.z_names.index(name)
        except ValueError:
            raise ModelError(f"no constrained signal {name!r}; have {self.z_names}") from None


def _state_names(prefix: str, n: int, given: Sequence[str] = ()) -> tuple[str, ...]:
    if given:
        return tuple(f"{prefix}.{g}" for g in given)
    return tuple(f"{prefix}[{i}]" for i in range(n))


def _check_no_feedthrough(pl: Plant, what: str) -> None:
    if np.any(pl.parts()["Dyu"] != 0.0):
        raise ModelError(f"{what}: the plant's measured outputs have direct feedthrough from u "
                         "(D != 0); a ZOH-sampled plant has none (Eq. 18) and the loop would be algebraic")


def plant_input_loop(plant: StateSpace | Plant, *, output_disturbance: bool = False,
                     constrain_input: bool = True, input_names: Sequence[str] | None = None) -> ClosedLoop:
    """Section IV: no feedback loop, the ILC adjusts the plant input u = r directly.

    System: x(k+1) = Ap x + Bu r + Bd d, y = Cy x + Dyd d (+ v).  Constrained signals:
    ``u`` (the plant input, C = 0, D = I) first, then the plant's own z outputs.

    Sample alignment: u(k) = r(k) is applied over [kT, (k+1)T) for k = 0..p-1, so the
    lifted rows of u are u(0..p-1) (offset 0) and ``Pz`` for u is the identity -- Eq. (17)
    written as Pz r <= u_max.  y keeps the one-step shift of Eq. (3): rows y(1..p) from
    r(0..p-1).  A plant z that is a state (e.g. an actuator lag output) has offset 1.

    Disturbance inputs: the plant's d, then (if ``output_disturbance``) v added to y (Eq. 1).
    """
    pl = as_plant(plant)
    P = pl.parts()
    n, nu, nd, ny, nzp = pl.system.n_states, pl.nu, pl.nd, pl.ny, pl.nz
    nv = ny if output_disturbance else 0
    B = np.hstack([P["Bu"], P["Bd"], np.zeros((n, nv))])
    Cy, Dy = P["Cy"], np.hstack([P["Dyu"], P["Dyd"], np.eye(ny)[:, :nv]])
    C_rows, D_rows, names = [Cy], [Dy], []
    if constrain_input:
        C_rows.append(np.zeros((nu, n)))
        D_rows.append(np.hstack([np.eye(nu), np.zeros((nu, nd + nv))]))
        names += list(input_names) if input_names is not None else list(channel_names("u", nu))
    C_rows.append(P["Cz"])
    D_rows.append(np.hstack([P["Dzu"], P["Dzd"], np.zeros((nzp, nv))]))
    names += list(pl.z_names)
    sys = StateSpace(pl.system.A, B, np.vstack(C_rows), np.vstack(D_rows), pl.dt)
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=channel_names("d", nd)[:nd] + (channel_names("v", nv) if nv else ()),
                      state_names=_state_names("plant", n, pl.state_names),
                      description="plant input loop (Section IV)")


def filtered_feedback_loop(plant: StateSpace | Plant, controller: StateSpace, hf: StateSpace, *,
                           output_disturbance: bool = False, constrain_controller_output: bool = True,
                           controller_output_names: Sequence[str] | None = None,
                           description: str = "filtered feedback loop (Eqs. 30-31)") -> ClosedLoop:
    """Classical control with a feedback filter H_f, Eqs. (30)-(31) (unity H_f: Eqs. 22-24).

    Blocks (all discrete, one T):
        plant (Eq. 18):      xp(k+1) = Ap xp + Bu u + Bd d,  y = Cy xp + Dyd d + v
        filter (Eq. 30):     xf(k+1) = Af xf + Bf y,          f = Cf xf + Df y
        controller (Eq. 19): xc(k+1) = Ac xc + Bc a,          u = Cc xc + Dc a,   a = r - f

    Closed-loop state ``[xc; xp; xf]`` (Eq. 23's [xc; xp] with the filter appended).
    Outputs ``[y; u; plant z]``: u is the controller/actuator signal with saturation limits
    (Eqs. 25-27, 31); it is omitted if ``constrain_controller_output`` is False (e.g. when the
    limited signal is an actuator lag output, a plant z).  Disturbances ``[d; v]`` with v the
    repeating output disturbance of Eq. (18)/(22) (present if ``output_disturbance``).

    Sample alignment: y rows y(1..p) (Eq. 3).  u rows: if Dc Df != 0, u(k) depends on r(k)
    and the rows are u(0..p-1), the samples applied during the trial (Pc of Eq. 25 with Dc on
    the diagonal); if the controller loses a step (Dc = 0) u is strictly proper in r and the
    rows are u(1..p).  Then also C_CL B_CL = 0 (Eq. 24 remark): lifting handles the relative
    degree 2 of y by the shift of Section V.E (see ``lifting.lift``).
    """
    pl = as_plant(plant)
    _check_no_feedthrough(pl, "filtered_feedback_loop")
    for blk, name in ((controller, "controller"), (hf, "hf")):
        if not isinstance(blk, StateSpace):
            raise ModelError(f"{name} must be a StateSpace, got {type(blk).__name__}")
    T = same_dt(pl.system, controller, hf, what="filtered_feedback_loop")
    P = pl.parts()
    ny, nu, nd, nzp = pl.ny, pl.nu, pl.nd, pl.nz
    if hf.n_inputs != ny:
        raise ModelError(f"hf has {hf.n_inputs} inputs, the plant has {ny} measured outputs")
    nf_out = hf.n_outputs
    if controller.n_inputs != nf_out:
        raise ModelError(f"controller has {controller.n_inputs} inputs, hf has {nf_out} outputs")
    if controller.n_outputs != nu:
        raise ModelError(f"controller has {controller.n_outputs} outputs, the plant has {nu} control inputs")
    m = nf_out
    nv = ny if output_disturbance else 0
    nxc, nxp, nxf = controller.n_states, pl.system.n_states, hf.n_states
    Ac, Bc, Cc, Dc = controller.A, controller.B, controller.C, controller.D
    Af, Bf, Cf, Df = hf.A, hf.B, hf.C, hf.D
    Cy, Dyd = P["Cy"], P["Dyd"]
    Zc = np.zeros
    # exogenous w = [r (m); d (nd); v (nv)]
    Iv = np.eye(ny)[:, :nv]
    # measured y = Cy xp + Dyd d + v  ->  My x + Ny w
    My = np.hstack([Zc((ny, nxc)), Cy, Zc((ny, nxf))])
    Ny = np.hstack([Zc((ny, m)), Dyd, Iv])
    # a = r - f = r - Cf xf - Df y
    Ma = -np.hstack([Zc((m, nxc)), Zc((m, nxp)), Cf]) - Df @ My
    Na = np.hstack([np.eye(m), Zc((m, nd + nv))]) - Df @ Ny
    # u = Cc xc + Dc a
    Mu = np.hstack([Cc, Zc((nu, nxp + nxf))]) + Dc @ Ma
    Nu = Dc @ Na
    A = np.vstack([
        np.hstack([Ac, Zc((nxc, nxp + nxf))]) + Bc @ Ma,
        np.hstack([Zc((nxp, nxc)), P["Ap"], Zc((nxp, nxf))]) + P["Bu"] @ Mu,
        np.hstack([Zc((nxf, nxc + nxp)), Af]) + Bf @ My,
    ])
    B = np.vstack([
        Bc @ Na,
        P["Bu"] @ Nu + np.hstack([Zc((nxp, m)), P["Bd"], Zc((nxp, nv))]),
        Bf @ Ny,
    ])
    C_rows, D_rows, names = [My], [Ny], []
    if constrain_controller_output:
        C_rows.append(Mu)
        D_rows.append(Nu)
        names += list(controller_output_names) if controller_output_names is not None else list(channel_names("u", nu))
    Mz = np.hstack([Zc((nzp, nxc)), P["Cz"], Zc((nzp, nxf))]) + P["Dzu"] @ Mu
    Nz = P["Dzu"] @ Nu + np.hstack([Zc((nzp, m)), P["Dzd"], Zc((nzp, nv))])
    C_rows.append(Mz)
    D_rows.append(Nz)
    names += list(pl.z_names)
    sys = StateSpace(A, B, np.vstack(C_rows), np.vstack(D_rows), T)
    states = (_state_names("controller", nxc) + _state_names("plant", nxp, pl.state_names)
              + _state_names("filter", nxf))
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=(channel_names("d", nd) if nd else ()) + (channel_names("v", nv) if nv else ()),
                      state_names=states, description=description)


def unity_feedback_loop(plant: StateSpace | Plant, controller: StateSpace, *,
                        output_disturbance: bool = False, constrain_controller_output: bool = True,
                        controller_output_names: Sequence[str] | None = None) -> ClosedLoop:
    """Classical unity feedback, Eqs. (22)-(24); the constrained u is the controller output (Eqs. 25-27).

    State ``[xc; xp]`` and matrices exactly as Eq. (23)::

        A_CL = [[Ac, -Bc Cp], [Bp Cc, Ap - Bp Dc Cp]],  B_CL = [Bc; Bp Dc],  C_CL = [0, Cp]

    with the output disturbance v entering through -B_CL and directly in y (Eq. 22).  Dc = 0
    (a step lost for computation) is allowed: then C_CL B_CL = 0 and u has offset 1.  See
    :func:`filtered_feedback_loop` for the sample alignment.
    """
    pl = as_plant(plant)
    if not isinstance(controller, StateSpace) or not controller.is_discrete:
        raise ModelError("unity_feedback_loop: controller must be a discrete StateSpace")
    return filtered_feedback_loop(pl, controller, unity_filter(same_dt(controller, what="unity_feedback_loop"), pl.ny),
                                  output_disturbance=output_disturbance,
                                  constrain_controller_output=constrain_controller_output,
                                  controller_output_names=controller_output_names,
                                  description="unity feedback loop (Eqs. 22-24)")


def observer_feedback_loop(plant: StateSpace | Plant, K1: np.ndarray, K2: np.ndarray, K3: np.ndarray, *,
                           output_disturbance: bool = False, constrain_controller_output: bool = True,
                           controller_output_names: Sequence[str] | None = None) -> ClosedLoop:
    """State feedback through a steady-state Kalman filter or Luenberger observer, Eqs. (32)-(40).

        u(k) = K1 x_hat(k) + K2 r(k)                                     (32)
        x_hat(k+1) = Ap x_hat + Bu u + K3 (y(k) - Cy x_hat(k))           (33)

    Closed-loop state ``[xp; eps]``, eps = xp - x_hat (Eqs. 34-35)::

        A_CL = [[Ap + Bu K1, -Bu K1], [0, Ap - K3 Cy]],  B1 = [Bu K2; 0],  B2 = -[0; K3]

    Disturbances ``[d; v]``: plant disturbance inputs d (not known to the observer) and the
    output disturbance v (Eq. 34, present if ``output_disturbance``).  Outputs ``[y; u; plant z]``
    with u = [K1, -K1] x_CL + K2 r.

    Sample alignment: u(k) depends on r(k) through K2, so the rows of u are u(0..p-1) and the
    lifted map has K2 on its diagonal and K1 C_hat A_CL^(i-j-1) B1 below it (C_hat = [I, -I],
    Eq. 38).  Eq. (40) as printed puts K1 C_hat B1 + K2 on the diagonal, i.e. pairs x_hat(k+1)
    with r(k); the lifting here keeps every sample exact instead.
    """
    pl = as_plant(plant)
    _check_no_feedthrough(pl, "observer_feedback_loop")
    P = pl.parts()
    n, nu, nd, ny, nzp = pl.system.n_states, pl.nu, pl.nd, pl.ny, pl.nz
    K1 = as_matrix(K1, "K1", (nu, n))
    K2 = as_matrix(K2, "K2", (nu, None))
    K3 = as_matrix(K3, "K3", (n, ny))
    m = K2.shape[1]
    nv = ny if output_disturbance else 0
    Ap, Bu, Bd, Cy, Dyd = P["Ap"], P["Bu"], P["Bd"], P["Cy"], P["Dyd"]
    Z = np.zeros
    A = block_matrix([Ap + Bu @ K1, -Bu @ K1], [Z((n, n)), Ap - K3 @ Cy])
    B = np.vstack([np.hstack([Bu @ K2, Bd, Z((n, nv))]),
                   np.hstack([Z((n, m)), Bd - K3 @ Dyd, -K3 if nv else Z((n, 0))])])
    Mu = np.hstack([K1, -K1])
    Nu = np.hstack([K2, Z((nu, nd + nv))])
    C_rows = [np.hstack([Cy, Z((ny, n))])]
    D_rows = [np.hstack([Z((ny, m)), Dyd, np.eye(ny)[:, :nv]])]
    names: list[str] = []
    if constrain_controller_output:
        C_rows.append(Mu)
        D_rows.append(Nu)
        names += list(controller_output_names) if controller_output_names is not None else list(channel_names("u", nu))
    C_rows.append(np.hstack([P["Cz"], Z((nzp, n))]) + P["Dzu"] @ Mu)
    D_rows.append(P["Dzu"] @ Nu + np.hstack([Z((nzp, m)), P["Dzd"], Z((nzp, nv))]))
    names += list(pl.z_names)
    sys = StateSpace(A, B, np.vstack(C_rows), np.vstack(D_rows), pl.dt)
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=(channel_names("d", nd) if nd else ()) + (channel_names("v", nv) if nv else ()),
                      state_names=_state_names("plant", n, pl.state_names) + _state_names("estimation_error", n),
                      description="observer state feedback loop (Eqs. 32-40)")


def with_rate_outputs(cl: ClosedLoop, names: Sequence[str] | None = None) -> ClosedLoop:
    """Append the rate (z(k) - z(k-1)) / T of the chosen constrained signals as further z outputs.

    One delay state per chosen signal holds z(k-1) (appended after the loop's states; start it
    at z(-1), zero for a loop at rest).  Each rate output has the offset of its signal: for an
    offset-1 signal the rows are the rates at samples 1..p, which use z(0) from the reset state.
    Rate names are ``<name>_rate``.
    """
    chosen = list(cl.z_names) if names is None else list(names)
    idx = [cl.z_index(nm) for nm in chosen]
    s, T = cl.system, cl.dt
    ny, n = cl.ny, s.n_states
    k = len(idx)
    Cz, Dz = s.C[[ny + i for i in idx]], s.D[[ny + i for i in idx]]
    A = block_matrix([s.A, np.zeros((n, k))], [Cz, np.zeros((k, k))])
    B = np.vstack([s.B, Dz])
    C = np.vstack([np.hstack([s.C, np.zeros((s.n_outputs, k))]), np.hstack([Cz, -np.eye(k)]) / T])
    D = np.vstack([s.D, Dz / T])
    offs = tuple(cl.z_offsets) + tuple(cl.z_offsets[i] for i in idx)
    return ClosedLoop(StateSpace(A, B, C, D, T), ny=ny, nz=cl.nz + k,
                      z_names=cl.z_names + tuple(f"{nm}_rate" for nm in chosen),
                      n_disturbances=cl.n_disturbances, z_offsets=offs,
                      disturbance_names=cl.disturbance_names,
                      state_names=(cl.state_names + tuple(f"{nm}_prev" for nm in chosen)) if cl.state_names else (),
                      r0_to_x0=None if cl.r0_to_x0 is None else np.vstack([cl.r0_to_x0, np.zeros((k, cl.m))]),
                      description=cl.description + " + rates")
