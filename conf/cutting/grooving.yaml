# Grooving (SPEC 3, paper Table 2)
ks: 3500.0       # MPa (N/mm^2), specific cutting force
angle: 30.0      # deg, cutting-force angle beta; X-share u = sin(beta)
