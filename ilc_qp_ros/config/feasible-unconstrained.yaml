# Reference scenario, feasible trajectory, UNCONSTRAINED quadratic-cost ILC (Eq. 11 with
# deletion): the paper's baseline, Fig. 2 top row. It overdrives the actuator.
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file feasible-unconstrained.yaml
# Write floats with a decimal point and an exponent with a mantissa (1.0e-4, not 1e-4):
# YAML 1.1 reads 1e-4 as a string.
/**/ilc:
  ros__parameters:
    model_file: ""            # plant-format YAML; "" = the reference scenario (sim_plant/config/default.yaml)
    law: quadratic_cost
    constrained: false         # never the default: learning may command torque past the limits
    s: 1.0e-6                 # R = s I (Eq. 14); about sigma_min(P_D)^2 here (README, Choices)
    deletion: every_other     # keep y(2), y(4), ..., y(p) (Sec. II.D; this scenario's sampled zero: -3.31)
    solver: auto
    max_trials: 15            # then learning stops (the plant keeps the last reference); 0 = learn until stopped
    record_timeout: -1.0      # s; -1 = automatic (3 p T + 7 s): a lost record never stalls the loop
    trajectory:
      kind: optimal_rotation  # Sec. VII: rotate as far as possible in 1 s, torque within +/-115 N m;
                              # smoothing penalises torque changes: the torque ramps 0 -> limit over 12 samples
      smoothing: 1.3e-4
      peak_torque: 0.0        # 0 = as designed (rides the limit)
