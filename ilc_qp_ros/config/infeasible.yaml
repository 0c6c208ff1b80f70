# Reference scenario, INFEASIBLE trajectory (same shape, torque would peak at 140 N m),
# constrained quadratic-cost ILC: Figs. 3 (initial command adjusted) and 4.
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file infeasible.yaml
# Write floats with a decimal point and an exponent with a mantissa (1.0e-4, not 1e-4):
# YAML 1.1 reads 1e-4 as a string.
/**/ilc:
  ros__parameters:
    model_file: ""            # plant-format YAML; "" = the reference scenario (sim_plant/config/default.yaml)
    law: quadratic_cost
    constrained: true
    s: 1.0e-6                 # R = s I (Eq. 14); about sigma_min(P_D)^2 here (README, Choices)
    deletion: every_other     # keep y(2), y(4), ..., y(p) (Sec. II.D; this scenario's sampled zero: -3.31)
    step_bound: 1.0           # rad: Sec. VII's bounds on the steps ("for technical reasons"; the paper gives
                              # no value): above every step taken here (the first ones: 0.58 rad
                              # feasible, 0.93 rad infeasible), so never active; the QP is the paper's size
    solver: auto
    initial_command: paper    # Fig. 3 as the paper makes it: clip the torque, solve Eq. (31) for the command
    max_trials: 15            # then learning stops (the plant keeps the last reference); 0 = learn until stopped
    record_timeout: -1.0      # s; -1 = automatic (3 p T + 7 s): a lost record never stalls the loop
    trajectory:
      kind: optimal_rotation  # Sec. VII: rotate as far as possible in 1 s, torque within +/-115 N m;
                              # smoothing penalises torque changes: the torque ramps 0 -> limit over 12 samples
      smoothing: 1.3e-4
      peak_torque: 140.0      # N m: infeasible under the +/-115 N m limit
