# A force-deflection curve from a CSV, measured from the preloaded equilibrium (F(0) = 0);
# monotonic or not. Columns are found by their names, in any order: one deflection column
# (deflection_um, Deflection [mm], d / nm, ...) and one force column (force_N, Force [kN], ...).
defaults:
  - schema_tabulated  # this law's keys and types (pipeline/physics/joints.py, TabulatedJoint.Config)
  - _self_
law: tabulated
table: ???       # path to the CSV, e.g. joint.table=my_guideway.csv
mirror: false    # true: the table is one-sided (compression, d >= 0, as catalogues print it); mirror
                 # it, F(-d) = -F(d), for the guideway's two opposed ball rows
