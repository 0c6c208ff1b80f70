# Two-link arm (issue 16), both joints learnt at once: constrained quadratic-cost ILC (Eqs. 14-17,
# 28-29) on the coupled loop linearised along each trial's reference (ilc_qp_ros/arm.py), with
# each joint's own torque limit. Run with sim_plant/config/two_link.yaml as the plant.
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file two-link.yaml
# Per-joint parameters take one value for every joint or a list of one per joint
# (shoulder, elbow). Write floats with a decimal point and an exponent with a mantissa (1.0e-4).
/**/ilc:
  ros__parameters:
    model_file: two_link.yaml # the arm (links: 2), in sim_plant's config folder: the ILC's model is the plant's physics
    law: quadratic_cost
    constrained: true
    model_update: every_trial # linearise along each trial's reference (once: along the desired trajectory only)
    s: [1.0e-6, 1.0e-6]       # R = diag(s_j) (Eq. 14) per joint; sigma_min(P_D)^2 here is 1.1e-7
    deletion: [every_other, every_other]  # each joint's loop has a sampled zero near -3.31 (Sec. II.D)
    # u_max, u_min: not set = the model file's limits (shoulder +/-140 N m, elbow +/-40 N m)
    solver: auto
    max_trials: 12            # then learning stops (the plant keeps the last reference)
    record_timeout: 30.0      # s: the first trial after an installation compiles the arm's kernels (numba, ~10 s)
    trajectory:
      kind: file              # the optimal move of tools/arm_move.py (core.trajectory.optimal_move):
      file: two_link_move.csv # shoulder +2.58 rad, elbow -2.58 rad in 1 s from rest to rest, torques riding
                              # +/-140 N m (33 samples) and +/-40 N m (24 samples)
