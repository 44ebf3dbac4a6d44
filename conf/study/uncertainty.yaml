# Uncertainty study: how likely is a cut to chatter when the process and the slide are known only roughly?
# `python -m pipeline stage=study study=uncertainty` -> <experiment>/studies/uncertainty.zarr (docs/studies.md)
name: uncertainty   # the dataset: <experiment folder>/studies/uncertainty.zarr
kind: montecarlo    # montecarlo: the SLOP map of every sampled configuration, and their statistics
samples: 200        # sampled configurations
seed: 1             # seed of the sampling (the same seed gives the same samples)
sampling: lhs       # random | lhs (Latin hypercube) | sobol (scrambled Sobol' sequence, samples a power of 2)
sensitivity: false  # true: Sobol indices with Saltelli's design instead (see sobol.yaml)
confidence: 0.95    # the recommended cut is SLOP-stable with at least this probability: the lower end of its 95 % interval (needs >= 73 samples at 0.95 with wilson)
interval: wilson    # the 95 % interval of probability_stable: wilson | clopper-pearson
cut_chip_width: null      # mm, the cut whose probability is reported; null: the base configuration's ...
cut_spindle_speed: null   # rpm, ... most productive stable cut (with its margins)
parameters:         # the uncertain keys, nested by group; relative: numbers are multiples of the base value
  cutting:          # the process (conf/cutting/grooving.yaml)
    ks: {dist: normal, relative: true, mean: 1.0, sd: 0.05, low: 0.8, high: 1.2}   # Ks known to +-10 % (2 sd), cut at +-20 %
  structure:        # the slide: each damper known to a factor exp(+-0.3) (2 sd of ln: -26 % to +35 %), positive by construction
    b1: {dist: lognormal, relative: true, median: 1.0, sigma: 0.15}   # N s/m, damper at guideway 1
    b2: {dist: lognormal, relative: true, median: 1.0, sigma: 0.15}   # N s/m, damper at guideway 2
  joint:            # the guideways
    preload: {dist: uniform, relative: true, low: 0.8, high: 1.2}   # N, preload drifts +-20 % (running-in, heat)
