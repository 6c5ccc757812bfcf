# Passive leash: a cable on a constant-torque spring reel (Sect. 4.4.3, 4.6.3).
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a cable on a constant-torque reel.
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**:
  ros__parameters:
    actuator:
      mode: passive                           # active | passive | fixed
      passive_torque: -0.06                   # N m, tau_W' = -f_L* r_W: 3 N nominal tension (4.4.3.1)
/**/sim:
  ros__parameters:
    platform:
      kind: constant_velocity    # a person walking the leash
      velocity: [0.8, 0.0, 0.0]  # m/s
/**/imu_ingest:
  ros__parameters:
    calibration_duration_s: 0.0  # s; 0 = no start-up gyro-bias calibration: the platform
                                 # moves, so the vehicle is never at rest; the attitude
                                 # filter estimates the gyro bias in flight instead
/**/controller:
  ros__parameters:
    output: c                     # a | b | c | fixed | planar (Table 4.4)
