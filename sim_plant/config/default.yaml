# sim_plant reference scenario (the paper's Section VII robot made concrete).
#   ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/default.yaml
# The node is named "sim_plant" (ilc_qp_ros_msgs_py.PLANT_NODE_NAME). Floats are written
# with a decimal point: ROS refuses an integer for a double parameter.
# The ILC may load this same file as its model of the plant (sim_plant.params.load_yaml).
/**/sim_plant:
  ros__parameters:
    # one-link robot, Eq. (46): I q'' + b q' = u - gravity_torque sin(q) - coulomb_friction tanh(q'/friction_velocity)
    I: 10.0                  # kg m^2
    b: 1.0                   # N m s/rad
    gravity_torque: 0.0      # N m (m g l); 0 = off in the reference scenario
    coulomb_friction: 0.0    # N m; 0 = off in the reference scenario
    friction_velocity: 0.001 # rad/s, smoothing of the friction sign
    # actuator: first-order lag tau u' = w - u, output hard-limited (clamped integrator)
    tau: 0.02                # s
    u_max: 115.0             # N m
    u_min: -115.0            # N m
    # digital controller, zero-order hold: w(k) = Kp (r(k) - f(k)), f(k) = q(k) + Kv (q(k) - q(k-1))/T
    controller: p_rate       # p_rate | pd | pid | open_loop
    Kp: 1000.0               # N m/rad
    Kv: 0.14                 # s
    Kd: 0.0                  # N m s/rad (pd, pid)
    Ki: 0.0                  # N m/(rad s) (pid)
    T: 0.01                  # s
    p: 100                   # samples per trial (1 s)
    # integration
    substeps: 10             # per sample period
    integrator: auto         # auto | exact | rk4
    # state at every trial start
    q0: 0.0                  # rad
    qd0: 0.0                 # rad/s
    u0: 0.0                  # N m
    # measurement noise on the position
    noise_std: 0.0           # rad; 0 = off
    noise_seed: 0
    # node behaviour
    real_time_factor: 0.0    # 0 = as fast as possible, 1 = real time
    repeat_period: 0.0       # s; 0 = run only on a new reference
    joint_name: joint1
    joint_states_rate: 2000.0 # samples/s at most while /joint_states has subscribers; 0 = no limit
    wait_for_observers: 0    # hold the first trial until this many /joint_states subscribers are matched
    # mode streaming only (see streaming.yaml): a robot under ros2_control conventions
    mode: trial              # trial | streaming
    command_controller: forward_position_controller  # follows <name>/commands
    trajectory_controller: "" # also follow <name>/joint_trajectory; "" = off
    publish_clock: false     # simulated time on /clock (use_sim_time on every node)
    lockstep: false          # with publish_clock: wait for each sample's command
    lockstep_timeout: 0.5    # s of wall-clock time at most
    command_latency: 0.0     # s; a command takes effect this long after it arrived
