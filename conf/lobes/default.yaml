# Lobe cache: frequency grid of the receptance and load grid of the linearizations
f_min: 20.0      # Hz, lowest chatter frequency considered
f_max: 600.0     # Hz, highest chatter frequency considered
df: 0.125        # Hz, frequency step (converged to < 1 % of b_lim: tests/physics/test_lobes.py; refined
                 # at each linearization's modes where it is coarser than 0.07 zeta fn: docs/model.md section 5)
load_step: 0.5   # N, load grid step of the cache (loads are multiples of it)
