# A plant off the ILC's nominal model (the reference scenario) by tens of percent in several
# parameters, for `make demo SCENARIO=identified` (the ILC identifies it from its own trials):
#   inertia +25 %, damping -25 %, actuator lag +30 %, Kp -20 %, Kv +20 %.
# Everything else as sim_plant/config/default.yaml. Floats with a decimal point (ROS refuses
# an integer for a double parameter).
sim_plant:
  ros__parameters:
    I: 12.5                  # kg m^2 (nominal 10)
    b: 0.75                  # N m s/rad (nominal 1)
    gravity_torque: 0.0
    coulomb_friction: 0.0
    friction_velocity: 0.001
    tau: 0.026               # s (nominal 0.02)
    u_max: 115.0
    u_min: -115.0
    controller: p_rate
    Kp: 800.0                # N m/rad (nominal 1000)
    Kv: 0.168                # s (nominal 0.14)
    Kd: 0.0
    Ki: 0.0
    T: 0.01
    p: 100
    substeps: 10
    integrator: auto
    q0: 0.0
    qd0: 0.0
    u0: 0.0
    noise_std: 0.0
    noise_seed: 0
    real_time_factor: 0.0
    repeat_period: 0.0
    joint_name: joint1
    joint_states_rate: 2000.0
    wait_for_observers: 0
