# Preloaded Hertzian ball guideway (paper eq. 4-6): F(d) = k ((x0 + d)^1.5 - (x0 - d)^1.5)
defaults:
  - schema_hertz   # this law's keys and types (pipeline/physics/joints.py, HertzJoint.Config)
  - _self_
law: hertz
k: 7.55e9        # N/m^1.5, Hertz coefficient of one ball row
preload: 140.0   # N, preload force Fp (preload deflection x0 = (Fp/k)^(2/3), about 7.006 um)
