# sim_plant as a two-link planar arm (issue 16's scenario): shoulder and elbow, each joint with
# its own actuator lag, torque limit and digital controller.
#   ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/two_link.yaml
# links >= 1 selects the arm (sim_plant.arm); every per-joint parameter is a list of `links`
# entries. Floats are written with a decimal point: ROS refuses an integer for a double.
# The ILC loads this same file as its model of the arm (model_file).
/**/sim_plant:
  ros__parameters:
    links: 2
    joint_names: [shoulder, elbow]
    # links: M(q) q'' + C(q, q') q' + g(q) + B q' = u (sim_plant/arm.py)
    mass: [20.0, 10.0]             # kg
    length: [1.0, 0.8]             # m
    com: [0.5, 0.4]                # m, joint to centre of mass
    inertia: [1.6666666666666667, 0.5333333333333333]  # kg m^2 about the centre of mass (m l^2 / 12: slender rods)
    gravity: 0.0                   # m/s^2; 0 = a horizontal arm
    b: [1.0, 0.5]                  # N m s/rad, viscous damping per joint
    # actuators: first-order lag tau u' = w - u, output hard-limited (clamped integrator)
    tau: [0.02, 0.02]              # s
    u_max: [140.0, 40.0]           # N m
    u_min: [-140.0, -40.0]         # N m
    # digital controllers, zero-order hold: p_rate w = Kp (r - f), f = q + Kv (q(k) - q(k-1))/T
    controller: [p_rate, p_rate]   # p_rate | pd | pid | open_loop, per joint
    Kp: [2700.0, 210.0]            # N m/rad: about 100 M_jj(q = 0), as the one-link plant's 1000 for I = 10
    Kv: [0.14, 0.14]               # s
    Kd: [0.0, 0.0]                 # N m s/rad (pd, pid)
    Ki: [0.0, 0.0]                 # N m/(rad s) (pid)
    T: 0.01                        # s
    p: 100                         # samples per trial (1 s)
    substeps: 10                   # RK4 steps per sample period
    # state at every trial start
    q0: [0.0, 0.0]                 # rad
    qd0: [0.0, 0.0]                # rad/s
    u0: [0.0, 0.0]                 # N m
    # measurement noise on the positions
    noise_std: 0.0                 # rad; 0 = off
    noise_seed: 0
    # node behaviour (as default.yaml)
    real_time_factor: 0.0          # 0 = as fast as possible, 1 = real time
    repeat_period: 0.0             # s; 0 = run only on a new reference
    joint_states_rate: 2000.0      # samples/s at most while /joint_states has subscribers; 0 = no limit
    wait_for_observers: 0          # hold the first trial until this many /joint_states subscribers are matched
    mode: trial                    # trial | streaming (a robot under ros2_control conventions, for trial_runner)
    # streaming mode (as streaming.yaml): commands of one position per joint, in joint_names order
    command_controller: forward_position_controller
    trajectory_controller: ""      # also follow <name>/joint_trajectory; "" = off
    publish_clock: false           # true: simulated time on /clock (every node with use_sim_time:=true)
    lockstep: false                # with publish_clock: wait for each period's command
    lockstep_timeout: 0.5          # s of wall-clock time
    command_latency: 0.0           # s
