# Lobe cache: frequency grid of the receptance and load grid of the linearizations
f_min: 20.0      # Hz, lowest chatter frequency considered
f_max: 600.0     # Hz, highest chatter frequency considered
df: 0.25         # Hz, frequency step (converged: see tests/physics/test_lobes.py)
load_step: 0.5   # N, load grid step of the cache (loads are multiples of it)
