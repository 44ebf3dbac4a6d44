# Global sensitivity: which uncertainty matters most for b_crit and the stable share? (Sobol indices, SALib)
# `python -m pipeline stage=study study=sobol` -> <experiment>/studies/sobol.zarr (docs/studies.md)
name: sobol         # the dataset: <experiment folder>/studies/sobol.zarr
kind: montecarlo    # montecarlo: the SLOP map of every sampled configuration
samples: 256        # Saltelli's base N (a power of 2): N (D + 2) = 1792 configurations for these 5 keys
seed: 2             # seed of the scrambled Sobol' sequence of the design
sampling: sobol     # the design is Saltelli's extension of the Sobol' sequence
sensitivity: true   # first-order and total Sobol indices of every key, for b_crit per speed and the stable share
confidence: 0.95    # the recommended cut is SLOP-stable with at least this probability: the lower end of its 95 % interval (from the 2N base samples)
interval: wilson    # the 95 % interval of probability_stable: wilson | clopper-pearson
cut_chip_width: null      # mm, the cut whose probability is reported; null: the base configuration's ...
cut_spindle_speed: null   # rpm, ... most productive stable cut (with its margins)
parameters:         # the uncertain keys, as in uncertainty.yaml, with the cutting-force angle as a fifth
  cutting:          # the process
    ks: {dist: normal, relative: true, mean: 1.0, sd: 0.05, low: 0.8, high: 1.2}   # Ks +-10 % (2 sd)
    angle: {dist: normal, mean: 30.0, sd: 1.5, low: 24.0, high: 36.0}   # deg, beta +-3 deg (2 sd)
  structure:        # the slide
    b1: {dist: lognormal, relative: true, median: 1.0, sigma: 0.15}   # N s/m, damper 1 within -26 % to +35 % (2 sd of ln, a factor exp(+-0.3))
    b2: {dist: lognormal, relative: true, median: 1.0, sigma: 0.15}   # N s/m, damper 2 the same
  joint:            # the guideways
    preload: {dist: uniform, relative: true, low: 0.8, high: 1.2}   # N, preload +-20 %
