# Linear spring joint: the degenerate case (SLOP equals the linear lobes)
defaults:
  - schema_linear  # this law's keys and types (pipeline/physics/joints.py, LinearJoint.Config)
  - _self_
law: linear
stiffness: 5.995083e7   # N/m, = 3 k sqrt(x0) of the Hertz default at zero deflection
