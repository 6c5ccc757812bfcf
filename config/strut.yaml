# Strut on an active prismatic actuator: compression only (the vehicle rests on it).
# Vehicle: a 1.5 kg quadrotor of the 450 mm class; link: a strut (pushes only).
# Stacked on config/base.yaml (the shared values): only what this setup changes.
/**:
  ros__parameters:
    link:
      type: strut                             # cable | strut | bar
      force_min: -25.0                        # N, largest compression
      force_max: -0.5                         # N, a strut must keep pushing
/**/sim:
  ros__parameters:
    platform:
      kind: static
