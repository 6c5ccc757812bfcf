# The whole operation on a ship deck (issue 12): the vehicle starts at rest on the deck,
# takes off on the mission's request, flies tethered, lands back on the deck and is
# disarmed there (docs/operation.md). The cable setup's vehicle, link and winch; the deck
# of the in-process runner (tools/operation.py --surface deck), without the ship's way.
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**/sim:
  ros__parameters:
    platform:
      kind: ship                 # the deck of a ship, the issue's sea state
      heave_amplitude: 0.3       # m
      heave_frequency: 0.8       # rad/s
      roll_amplitude: 0.174533   # rad, 10 deg
      roll_frequency: 0.6        # rad/s
      pitch_amplitude: 0.087266  # rad, 5 deg
      pitch_frequency: 0.5       # rad/s
      mount_yaw: 1.570796        # rad, winch and gimbal athwartships: the roll lies in the
                                 # link's vertical plane, so the thrust angle can follow it
                                 # (docs/operation.md); the pitch is met by timing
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
