"""State-space models and the closed loops of the paper (Sections II, IV, V, VII).

Everything is a :class:`StateSpace` (discrete, or continuous before :func:`c2d_zoh`), SISO
or MIMO, with ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]``.  One module per
concept:

=================  ==========================================================================
``statespace``     :class:`StateSpace`, :func:`c2d_zoh` (ZOH by scipy's expm), :func:`series`,
                   :func:`all_pole_filter`, :class:`ModelError`
``plant``          :class:`Plant` (inputs u, d; outputs y, z), :func:`first_order_lag`,
                   :func:`actuated_plant` (actuator and plant discretised together)
``controllers``    controllers of Eqs. (19)-(21) and Section V.E, feedback filters of
                   Eq. (30), observer/regulator gains of Eqs. (32)-(33)
``loops``          :class:`ClosedLoop` and the loops of Section IV and Eqs. (22)-(40),
                   rate outputs; the sample alignment of constrained signals
``scenario``       the reference scenario of Section VII: :func:`link_plant` (the one
                   model of the link), :func:`reference_loop`, :data:`REFERENCE_PARAMS`
``ltv``            :class:`LTVSystem` (a loop linearised along a trajectory: matrices per
                   step) and :func:`lift_ltv`, its ``lifting.LiftedModel``
=================  ==========================================================================

Every public name is importable from ``ilc_qp_ros.core.models``.
"""

from . import controllers, loops, ltv, plant, scenario, statespace
from .controllers import (
    compensator,
    dc_reference_gain,
    integral,
    kalman_predictor_gain,
    low_pass_filter,
    lqr_gain,
    pd,
    pd_delay,
    pd_from_continuous,
    pid,
    place_observer,
    place_state_feedback,
    proportional,
    proportional_delay,
    rate_feedback,
    unity_filter,
)
from .loops import (
    ClosedLoop,
    filtered_feedback_loop,
    observer_feedback_loop,
    plant_input_loop,
    unity_feedback_loop,
    with_rate_outputs,
)
from .ltv import LTVSystem, lift_ltv
from .plant import Plant, actuated_plant, first_order_lag
from .scenario import REFERENCE_PARAMS, link_plant, reference_loop
from .statespace import ModelError, StateSpace, all_pole_filter, c2d_zoh, series, zoh_transition

__all__: list[str] = []
__all__ += statespace.__all__
__all__ += plant.__all__
__all__ += controllers.__all__
__all__ += loops.__all__
__all__ += ltv.__all__
__all__ += scenario.__all__
