# Telescopic bar on an active prismatic actuator: tension and compression.
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a telescopic bar (pushes and pulls).
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**:
  ros__parameters:
    link:
      type: bar                               # cable | strut | bar
      force_min: -20.0                        # N, largest compression
      force_max: 20.0                         # N
/**/sim:
  ros__parameters:
    platform:
      kind: circle               # a ground vehicle driving a circle
      circle_radius: 3.0         # m
      circle_rate: 0.2           # rad/s
      circle_heading: tangent
/**/imu_ingest:
  ros__parameters:
    calibration_duration_s: 0.0  # s; 0 = no start-up gyro-bias calibration: the platform
                                 # moves, so the vehicle is never at rest; the attitude
                                 # filter estimates the gyro bias in flight instead
