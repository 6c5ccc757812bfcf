# Planar, IMU-only: fixed-length cable, static platform, motion in the x-z plane (Sect. 4.8).
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a cable of fixed length (actuator values unused).
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**:
  ros__parameters:
    actuator:
      mode: fixed                             # active | passive | fixed
      fixed_length: 1.5                       # m, l of the reduced model (4.87)
/**/sim:
  ros__parameters:
    platform:
      kind: static
    initial:
      link_length: 1.5           # m (a fixed link uses actuator.fixed_length)
/**/estimator:
  ros__parameters:
    mode: planar              # general (IMU + 3 encoders) | planar (IMU only)
/**/controller:
  ros__parameters:
    controller: sfl               # dfl | hierarchical | sfl
    output: planar                     # a | b | c | fixed | planar (Table 4.4)
