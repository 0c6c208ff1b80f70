# trial_runner for the simulated two-link arm (sim_plant with two_link.yaml in mode streaming),
# its joints "shoulder" and "elbow" under ros2_control's forward_position_controller (one
# position per joint and controller cycle, in this order):
#   ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/two_link.yaml \
#       -p mode:=streaming -p publish_clock:=true -p lockstep:=true -p lockstep_timeout:=2.0
#   ros2 run ilc_qp_ros trial_runner --ros-args --params-file ilc_qp_ros/config/trial_runner_two_link.yaml
#   ros2 run ilc_qp_ros ilc_node --ros-args --params-file ilc_qp_ros/config/two-link.yaml -p use_sim_time:=true
# The limits are wide: the learned references of the scenario (every other sample deleted) move
# the elbow's command by up to 0.8 rad per sample; the actuators' torque limits are the efforts.
/**/trial_runner:
  ros__parameters:
    use_sim_time: true           # the simulator's /clock
    joints: [shoulder, elbow]
    home: [0.0, 0.0]             # rad: the arm model's q0
    sample_time: 0.01            # s: the arm model's T
    command_interface: forward
    controller: forward_position_controller
    homing_speed: 0.25
    homing_min_duration: 1.0     # s: the way home after a trial is 2.6 rad per joint
    position_tolerance: 1.0e-8
    velocity_tolerance: 1.0e-7
    settle_samples: 10
    settle_timeout: 10.0
    stamp_tolerance: 0.25
    command_deadline: 0.5
    trajectory_lead: 0.1
    joint_limits:
      shoulder:
        has_position_limits: true
        min_position: -1.0       # rad (the scenario's commands: -0.016 .. 2.70)
        max_position: 3.5
        has_velocity_limits: true
        max_velocity: 100.0      # rad/s (its commands change by at most 16 rad/s per sample)
        has_acceleration_limits: false
        max_acceleration: 0.0
        has_jerk_limits: false
        max_jerk: 0.0
        has_effort_limits: true
        max_effort: 140.0        # N m: the actuator's limit
      elbow:
        has_position_limits: true
        min_position: -4.5       # rad (-3.63 .. 0.08)
        max_position: 1.0
        has_velocity_limits: true
        max_velocity: 200.0      # rad/s (at most 82 rad/s per sample)
        has_acceleration_limits: false
        max_acceleration: 0.0
        has_jerk_limits: false
        max_jerk: 0.0
        has_effort_limits: true
        max_effort: 40.0
