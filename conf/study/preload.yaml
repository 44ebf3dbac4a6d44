# Design study: which guideway preload gives the slide the largest stable region at the loads of this feed?
# `python -m pipeline stage=study study=preload` -> <experiment>/studies/preload.zarr (docs/studies.md)
name: preload       # the dataset: <experiment folder>/studies/preload.zarr
kind: grid          # grid: the SLOP map at every value (every combination of the values of two keys)
parameters:         # the varied configuration keys, nested by group as in conf/ (a coordinate each, named `preload`)
  joint:            # the Hertz guideway law (conf/joint/hertz.yaml)
    preload:        # N, the preload force Fp of each guideway; the default 140 N is one of the values
      values: [50.0, 80.0, 110.0, 140.0, 200.0, 260.0, 330.0, 400.0]   # N: light to heavy preload of this size
