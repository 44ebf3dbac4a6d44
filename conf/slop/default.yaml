# Linear baseline of the SLOP diagram (paper Fig. 18)
baseline_load: 0.0   # N, tool X-force of the single linearization used as baseline
