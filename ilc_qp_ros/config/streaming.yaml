# The feasible scenario (feasible.yaml) learned on a streaming robot: sim_plant in mode
# streaming (sim_plant/config/streaming.yaml) driven by trial_runner (trial_runner.yaml),
# all on the simulated time the plant publishes on /clock:
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file ilc_qp_ros/config/streaming.yaml
# The ILC needs nothing else: the runner's records carry position, velocity and effort, and
# torque_base model (the default) never uses a demanded torque, which a robot cannot report.
/**/ilc:
  ros__parameters:
    use_sim_time: true        # the plant's /clock (drop this line on a robot in real time)
    model_file: ""            # plant-format YAML; "" = the reference scenario (sim_plant/config/default.yaml)
    law: quadratic_cost
    constrained: true
    s: 1.0e-6                 # R = s I (Eq. 14); about sigma_min(P_D)^2 here (README, Choices)
    deletion: every_other     # keep y(2), y(4), ..., y(p) (Sec. II.D; this scenario's sampled zero: -3.31)
    step_bound: 1.0           # rad: Sec. VII's bounds on the steps (as feasible.yaml): never active here
    solver: auto
    torque_base: model        # the limits bind the model's predicted torque: no demanded torque needed
    max_trials: 15            # then learning stops (the runner holds the robot at home); 0 = learn until stopped
    record_timeout: -1.0      # s; -1 = automatic (3 p T + 7 s, wall clock): a refused or lost record never stalls the loop
    trajectory:
      kind: optimal_rotation  # Sec. VII: rotate as far as possible in 1 s, torque within +/-115 N m;
                              # smoothing penalises torque changes: the torque ramps 0 -> limit over 12 samples
      smoothing: 1.3e-4
      peak_torque: 0.0        # 0 = as designed (rides the limit)
