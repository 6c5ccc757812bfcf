# The whole operation on a static slope of 50 degrees (issue 12): the vehicle starts at rest
# on the slope, takes off on the mission's request, flies tethered, lands back on it with
# the thrust axis on the surface normal (y^b, inclined hovering) and is disarmed there
# (docs/operation.md). The cable setup's vehicle, link and winch.
# SITL limit (docs/operation.md): the emulated winch starts idle, without a brake, so the
# vehicle slides down the slope (tan 50 deg > mu 0.6) before the stack tensions the link; the
# flight needs a winch brake in the simulator first. The in-process runner flies it
# (python -m tethered_uav_ros.tools.operation --surface slope --slope-deg 50).
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**/sim:
  ros__parameters:
    platform:
      slope: 0.872665             # rad, 50 deg about y_C (x_C downhill)
    initial:
      link_length: 1.0           # m, the centre of mass 1 m from the anchor in the slope's
                                 # plane: the controller's operation.touchdown_xy
      on_platform: true          # at rest on the slope, not held in the air
    contact:
      enabled: true              # the landing gear on the slope (sim/contact.py)
/**/estimator:
  ros__parameters:
    ground:
      enabled: true              # the ground estimator while the vehicle stands on the slope
/**/controller:
  ros__parameters:
    operation:
      enabled: true              # take-off, flight and landing phases (docs/operation.md)
      slope: 0.872665             # rad, the slope (y^b: the thrust axis on its normal)
/**/mission:
  ros__parameters:
    operation: true              # take off, fly, land, disarm on the slope
    flight_hold_s: 10.0          # s, the tethered flight at the flight point
