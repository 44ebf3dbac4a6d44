# Force-deflection curve from a CSV (header deflection_um|deflection_m,force_N|force_kN),
# measured from the preloaded equilibrium (F(0) = 0); monotonic or not.
law: tabulated
k: 7.55e9        # unused by this law
preload: 140.0   # unused by this law
stiffness: 5.995e7   # unused by this law
table: ???       # path to the CSV, e.g. joint.table=my_guideway.csv
