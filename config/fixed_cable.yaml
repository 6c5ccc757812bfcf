# Fixed-length cable: no link actuator, the vehicle flies on a sphere of radius l.
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a cable of fixed length (actuator values unused).
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**:
  ros__parameters:
    actuator:
      mode: fixed                             # active | passive | fixed
      fixed_length: 2.0                       # m, the constant link length
/**/sim:
  ros__parameters:
    platform:
      kind: static
/**/controller:
  ros__parameters:
    output: fixed                     # a | b | c | fixed | planar (Table 4.4)
