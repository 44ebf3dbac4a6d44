# Preloaded Hertzian ball guideway (SPEC 1, paper eq. 4-6)
law: hertz
k: 7.55e9        # N/m^1.5, Hertz coefficient of one ball row
preload: 140.0   # N, preload force Fp (x0 = (Fp/k)^(2/3))
stiffness: 5.995e7   # N/m, unused by this law (see joint/linear.yaml)
table: null      # unused by this law
