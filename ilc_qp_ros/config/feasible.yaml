# Reference scenario, feasible trajectory, constrained quadratic-cost ILC (Eqs. 28-29 with
# the lagged actuator torque as the constrained signal): the paper's Fig. 2, bottom row.
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file feasible.yaml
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
    max_trials: 15            # then learning stops (the plant keeps the last reference); 0 = learn until stopped
    record_timeout: -1.0      # s; -1 = automatic (3 p T + 7 s): a lost record never stalls the loop
    trajectory:
      kind: optimal_rotation  # Sec. VII: rotate as far as possible in 1 s, torque within +/-115 N m;
                              # smoothing penalises torque changes: the torque ramps 0 -> limit over 12 samples
      smoothing: 1.3e-4
      peak_torque: 0.0        # 0 = as designed (rides the limit)
