# The whole operation on a ship deck (issue 12): the vehicle starts at rest on the deck,
# takes off on the mission's request, flies tethered, lands back on the deck and is
# disarmed there (docs/operation.md). The cable setup's vehicle, link and winch.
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
    initial:
      link_length: 1.0           # m, the centre of mass 1 m from the anchor in the deck's
                                 # plane: the controller's operation.touchdown_xy
      on_platform: true          # at rest on the deck, not held in the air
    contact:
      enabled: true              # the landing gear on the deck (sim/contact.py)
/**/imu_ingest:
  ros__parameters:
    calibration_duration_s: 0.0  # s; 0 = no start-up gyro-bias calibration: the platform
                                 # moves, so the vehicle is never at rest; the attitude
                                 # filter estimates the gyro bias in flight instead
/**/estimator:
  ros__parameters:
    ground:
      enabled: true              # the ground estimator while the vehicle stands on the deck
/**/controller:
  ros__parameters:
    operation:
      enabled: true              # take-off, flight and landing phases (docs/operation.md)
      moving_deck: true          # touchdown and lift-off timed by the deck-motion predictor
/**/mission:
  ros__parameters:
    operation: true              # take off, fly, land, disarm on the deck
    flight_hold_s: 10.0          # s, the tethered flight at the flight point
