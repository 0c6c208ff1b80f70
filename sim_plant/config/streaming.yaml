# sim_plant as a robot under ros2_control conventions, for trial_runner (mode streaming):
#   ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/streaming.yaml
# It follows forward_position_controller/commands (one position per sample), publishes
# joint_states every T with effort, keeps its state between trials, and is the clock:
# simulated time on /clock (run every node with -p use_sim_time:=true), advanced in
# lockstep with the commands, so nothing waits in real time and no command is late.
# The robot is the reference scenario of default.yaml (the ILC's default model).
/**/sim_plant:
  ros__parameters:
    mode: streaming
    command_controller: forward_position_controller
    publish_clock: true
    lockstep: true
    lockstep_timeout: 2.0    # s of wall-clock time: a client stalled longer (a busy machine) misses a period
    real_time_factor: 0.0    # 0 = as fast as the commands come; 1 = real time
    command_latency: 0.0
    joint_name: joint1
