# Linear spring joint: the degenerate case (SLOP == linear lobes)
law: linear
k: 7.55e9        # unused by this law
preload: 140.0   # unused by this law
stiffness: 5.995083e7   # N/m, = 3 k sqrt(x0) of the Hertz default at zero deflection
table: null
