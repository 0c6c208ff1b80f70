# trial_runner for the simulated one-link robot (sim_plant, mode streaming), the reference
# scenario's joint "joint1" under ros2_control's forward_position_controller:
#   ros2 run ilc_qp_ros trial_runner --ros-args --params-file ilc_qp_ros/config/trial_runner.yaml
# For a robot of your own: its joints, the ILC model's initial position (home), its sample
# period, and its joint limits, named as ros2_control's joint_limits parameters name them
# (copy them from the robot's joint_limits.yaml). Position and velocity limits are required.
/**/trial_runner:
  ros__parameters:
    use_sim_time: true           # the simulator's /clock; false (or drop it) on a robot in real time
    joints: [joint1]
    home: [0.0]                  # rad: the ILC model's q0
    sample_time: 0.01            # s: the ILC model's T, one command per controller cycle
    command_interface: forward   # forward: <controller>/commands; trajectory: <controller>/joint_trajectory
    controller: forward_position_controller
    homing_speed: 0.25           # share of the velocity/acceleration/jerk limits the homing motion uses
    homing_min_duration: 0.2     # s
    position_tolerance: 1.0e-8   # rad: at rest at home before each trial (a simulator settles that far;
    velocity_tolerance: 1.0e-7   # rad/s   a robot's encoders and noise want far larger tolerances)
    settle_samples: 10           # ...for this many consecutive samples
    settle_timeout: 10.0         # s: then a WARN status, and it keeps waiting
    stamp_tolerance: 0.25        # share of T: a joint state's stamp is the sample of instant t_k
    command_deadline: 0.5        # share of T: each command goes out at least this long before its cycle
    trajectory_lead: 0.1         # s: command_interface trajectory, the first point this long after sending
    joint_limits:
      joint1:
        has_position_limits: true
        min_position: -0.5       # rad (the feasible scenario's commands: -0.0003 .. 2.356)
        max_position: 3.0
        has_velocity_limits: true
        max_velocity: 8.0        # rad/s (its commands change by at most 4.95 rad/s per sample)
        has_acceleration_limits: true
        max_acceleration: 2000.0 # rad/s^2 (the first command's step: 495 rad/s^2)
        has_jerk_limits: false
        max_jerk: 0.0
        has_effort_limits: true
        max_effort: 115.0        # N m: the actuator's limit
