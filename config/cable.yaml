# Cable tether on an active winch (the default configuration).
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a taut cable on a winch drum.
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**/sim:
  ros__parameters:
    platform:
      kind: ship                 # the deck of a moving boat
      heave_amplitude: 0.2       # m
      heave_frequency: 0.8       # rad/s
      roll_amplitude: 0.05       # rad
      roll_frequency: 0.6        # rad/s
      pitch_amplitude: 0.03      # rad
      pitch_frequency: 0.5       # rad/s
      forward_speed: 1.0         # m/s
      yaw_rate: 0.03             # rad/s
/**/imu_ingest:
  ros__parameters:
    calibration_duration_s: 0.0  # s; 0 = no start-up gyro-bias calibration: the platform
                                 # moves, so the vehicle is never at rest; the attitude
                                 # filter estimates the gyro bias in flight instead
