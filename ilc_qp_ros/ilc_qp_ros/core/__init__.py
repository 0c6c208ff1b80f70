"""ROS-free mathematics of constrained ILC: models, lifting, learning laws, QP solvers."""

from .models import (ClosedLoop, ModelError, Plant, StateSpace, actuated_plant, c2d_zoh, compensator,
                     dc_reference_gain, filtered_feedback_loop, first_order_lag, integral,
                     kalman_predictor_gain, link_plant, low_pass_filter, lqr_gain, observer_feedback_loop,
                     pd, pd_delay, pd_from_continuous, pid, place_observer, place_state_feedback,
                     plant_input_loop, proportional, proportional_delay, rate_feedback, reference_loop,
                     REFERENCE_PARAMS, series, unity_feedback_loop, unity_filter, with_rate_outputs)
from .lifting import (LiftedModel, LiftingError, UnstableSampledZeroWarning, has_unstable_sampled_zero, lift,
                      markov_parameters, relative_degree, sampled_zeros, smallest_singular_value, toeplitz,
                      warn_if_deletion_needed)
from .deletion import Deletion, SampledZeroWarning, check_sampled_zero, reciprocal_condition
from .qp import (KKTResidual, QPResult, QPSetupError, QPSolver, kkt_residual, make_solver, register_solver,
                 solver_names)
from .sparse import SparseFormulationError, SparseLiftedModel, SparseTrialModel
from .laws import (ConstraintSet, ContractionMappingILC, FeasibleReference, LawInputError, LearningLaw, Limits,
                   PartialIsometryILC, QuadraticCostILC, SparseQuadraticCostILC, TrialModel, UpdateResult,
                   UpdateStatus, project_feasible)
from .learner import IterativeLearner
