# Shared by every configuration: the vehicle, the link and actuator defaults, and the
# node settings that do not depend on the link type. Each config/<name>.yaml is stacked
# on this file (--params-file config/base.yaml --params-file config/<name>.yaml; the
# later file wins per parameter); the launchers pass both. test/test_config_files.py
# fails when a value is written twice.
# Units: SI (m, kg, s, N, N m, rad). f_L positive = tension.
/**:
  ros__parameters:
    gravity: 9.80665                          # m/s^2
    vehicle:
      mass: 1.5                               # kg, m_R
      inertia_diag: [0.029, 0.029, 0.055]     # kg m^2, J_R in F_R (FLU)
      inertia_offdiag: [0.0, 0.0, 0.0]        # kg m^2, (xy, xz, yz)
      thrust_min: 0.5                         # N, keeps the rotors spinning
      thrust_max: 35.0                        # N, about 2.4 times the weight
      max_tilt: 1.0                           # rad, planning limit of the tilt of z_R
      max_body_rate: 5.0                      # rad/s, planning limit of |omega_R|
    link:
      type: cable                             # cable | strut | bar
      force_min: 1.0                          # N, minimum tension that keeps the cable taut
      force_max: 30.0                         # N
      length_min: 0.3                         # m
      length_max: 8.0                         # m
      stiffness: 20000.0                      # N/m, compliant link model of the simulator
      damping: 40.0                           # N s/m
    actuator:
      mode: active                            # active | passive | fixed
      inertia: 0.0001                         # kg m^2, J_W (drum and motor rotor)
      radius: 0.02                            # m, r_W (drum radius)
      passive_torque: 0.0                     # N m, tau_W' (passive only)
      fixed_length: 0.0                       # m (fixed only)
      max_torque: 0.5                         # N m, |tau_W| bound of the winch motor
# --- how the launchers start the nodes (scripts/launch_stack.sh, scripts/run_sim.sh; no
# node reads this block) ---
/**/launch:
  ros__parameters:
    compose: [imu_ingest, estimator, controller]  # one process, `composed`, for the IMU ->
                                 # estimate -> command chain (docs/launching.md "Composed fast
                                 # path"); `separate`: every node in its own process (also
                                 # `--compose separate` of the launchers). The bridge stays
                                 # apart: with it no flight measured clearly better
    handoff: none                # or [imu/data, tether/state]: handed from node to node in
                                 # the process (ros/handoff.py); not the default: cheaper per
                                 # message, but the flights did not measure better, and
                                 # imu/data then overtakes the encoder samples queued behind
                                 # it after a stall, which the estimator's arrival-time
                                 # staleness (0.1 s) may read as an encoder gap
# --- per-node blocks, keyed /**/<node> so they apply in any namespace; every other
# parameter keeps the default its node declares (run a node
# with --help to see them all, with units and ranges) ---
/**/sim:
  ros__parameters:
    link_model: compliant        # compliant | rigid
    dt_s: 0.002                  # s, RK4 step in real time: 500 Hz keeps the simulator
                                 # within one core beside the whole stack (the cable's
                                 # stiffest mode, ~280 rad/s, is well inside RK4's range)
    autopilot_divider: 2         # the PX4-like rate loop every 2nd step (250 Hz)
    steps_per_wake: 2            # the real-time loop sleeps every 2nd step (4 ms)
    publish_rate_hz: 25.0        # Hz, platform/odom, platform/accel, sim/truth/*: a deck
                                 # or a ground vehicle moves slowly (0.2-0.8 rad/s), and each
                                 # message costs every subscriber ~0.5 ms of CPU
    initial:
      link_length: 2.0           # m (a fixed link uses actuator.fixed_length)
      elevation: 0.9             # rad
    winch:
      port: 5760                 # TCP on 127.0.0.1 (ODrive ASCII emulator)
    gimbal:
      port: 5761                 # TCP on 127.0.0.1 (encoder-board emulator)
      rate_hz: 100.0             # Hz, line rate of the board
/**/mavlink_bridge:
  ros__parameters:
    connection_url: udpin:127.0.0.1:14540   # PX4 SITL offboard link (here: the simulator)
    heartbeat_type: 6            # MAV_TYPE_GCS; use 18 (onboard controller) beside a real GCS
    highres_imu_rate_hz: 100.0   # Hz; the observers need >= 50 Hz (max_sample_period 0.02 s)
    command_timeout_s: 0.3       # s; longer than the controller's stale_timeout.estimate_s
                                 # (0.2 s) plus a command period: a late estimate is bridged
                                 # by the controller's own hold, not by this stale guard
/**/winch_driver:
  ros__parameters:
    port_url: socket://127.0.0.1:5760       # a real winch: /dev/ttyACM0
    timeout_s: 0.2                          # s; the emulator shares 2 cores with the stack
/**/gimbal_driver:
  ros__parameters:
    port_url: socket://127.0.0.1:5761       # a real board: /dev/ttyUSB0
    expected_rate_hz: 100.0                 # Hz, as the board is configured
/**/imu_ingest:
  ros__parameters:
    source_frame: frd            # the autopilot's HIGHRES_IMU (mavlink/imu/raw)
/**/estimator:
  ros__parameters:
    mode: general              # general (IMU + 3 encoders) | planar (IMU only)
    publish_rate_hz: 33.3      # Hz, tether/state and vehicle/odom: every 3rd IMU sample
                               # (each message costs every subscriber ~0.5 ms of CPU)
    vehicle_odom_rate_hz: 50.0 # Hz, at most: vehicle/odom is for users and the analysis
                               # (the controller reads tether/state); at estimates faster
                               # than this it is decimated (building and publishing it was
                               # ~1/3 of the estimator's IMU callback at 250 Hz)
    observer:
      min_link_force_n: 2.0      # N; below it the attitude is predicted only (4.106): (4.80)
                                 # uses the commanded thrust, which leads the produced one by
                                 # the rotor lag and the command latency (~1 N in transients)
      input_delay_s: 0.05        # s; f_R acting at an IMU sample = the command stamped
                                 # 50 ms earlier (command link ~20 ms + 30 ms rotor lag)
      attitude_kp_1_s: 1.5       # 1/s; the TRIAD correction's time constant 0.67 s: slower
                                 # than the default 4 so that the transient errors of
                                 # (4.80) in manoeuvres average out (the gyro carries)
      attitude_ki_1_s2: 0.5625   # 1/s^2 = kp^2 / 4 (critically damped bias loop)
/**/controller:
  ros__parameters:
    rate_loop_bandwidth_rad_s: [9.0, 9.0, 8.5]  # rad/s, K_w of the simulator's PX4-like rate
                                   # loop: P/(J+D) = 0.30/0.032, 0.50/0.055, and 1/t63 of its
                                   # step response with the 30 ms rotor lag (9.1, 9.1, 8.5)
    controller: dfl               # dfl | hierarchical | sfl
    rate_hz: 33.3                  # Hz, one step per estimate: the poles are -1.5..-3 1/s
                                   # and the rate loop ~9 rad/s, 33 Hz is ample
    stale_timeout:
      estimate_s: 0.2              # s, 6 estimates at 33 Hz (a loaded 2-core SITL machine
                                   # delays single estimates by up to ~0.1 s)
    poles:                         # 1/s. The DFL's 4th-order gains (product of the poles:
                                   # 840 for -4..-7) multiply the estimation noise into
                                   # rate commands; -1.5..-3 cut that noise ~12x (measured
                                   # in-process at 5x the default state noise)
      link_length: [-1.5, -2.0, -2.5, -3.0]
      elevation: [-1.5, -2.0, -2.5, -3.0]
      azimuth: [-1.5, -2.0, -2.5, -3.0]
      link_force: [-2.0, -3.0]
      thrust_angle: [-2.0, -3.0]
      yaw: [-2.0, -3.0]
    output: a                     # a | b | c | fixed | planar (Table 4.4)
