# Rigid slide on two guideways (docs/model.md section 3, paper Table 1)
mass: 85.0       # kg
inertia: 6.0     # kg m^2, about Z through the centre of gravity
l1: 210.0        # mm, guideway 1 at -l1 from the centre of gravity
l2: 20.0         # mm, guideway 2 at +l2
l3: 140.0        # mm, tool tip at +l3
b1: 6000.0       # N s/m, viscous damper at guideway 1
b2: 6000.0       # N s/m, viscous damper at guideway 2
