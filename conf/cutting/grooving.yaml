# Grooving (paper Table 2)
ks: 3500.0       # MPa (N/mm^2), specific cutting force
angle: 30.0      # deg, cutting-force angle beta; X-share u = sin(beta)
workpiece_diameter: 100.0   # mm, for the cutting speed v_c = pi D n of the removal rate b h v_c (our choice)
