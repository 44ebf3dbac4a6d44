# Nonlinear time-domain sweep (paper section 5.3; docs/model.md, "Time-domain model")
dt: 5.0e-5       # s, fixed integration step
groove_depth: 2.4   # mm; the cut lasts groove_depth / feed revolutions
spindle_speed: {start: 3000.0, stop: 6000.0, step: 30.0}   # rpm (101 speeds)
chip_width: {start: 0.5, stop: 5.0, step: 0.05}            # mm (91 chip widths)
chunk: 48        # cuts per task edge: a task is chunk x chunk cuts (also the zarr chunk)
r1: 1.0          # unstable when A_end > r1 A_first ...
r0: 1.0e-6       # ... or when A_end > A_prev and A_end > r0 A_first
start: step      # step: at rest on a smooth surface; static: static equilibrium + a small kick
kick: 0.1        # um, tool displacement added to the static start
early_stop: false   # true: a cut stops once its verdict can no longer change (same verdicts, faster)
