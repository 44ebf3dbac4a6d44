# Design study over two keys: preload x damper of guideway 1, the stable share as a heat map (Fig. D1).
# `python -m pipeline stage=study study=design` -> <experiment>/studies/design.zarr (docs/studies.md)
name: design        # the dataset: <experiment folder>/studies/design.zarr
kind: grid          # grid: every combination of the values below (6 x 4 = 24 SLOP maps)
parameters:         # the varied configuration keys, nested by group as in conf/
  joint:            # the Hertz guideway law
    preload: {start: 70.0, stop: 420.0, step: 70.0}   # N, 70, 140, ..., 420 (the default 140 N among them)
  structure:        # the slide (conf/structure/slide.yaml)
    b1: {values: [3000.0, 6000.0, 9000.0, 12000.0]}   # N s/m, viscous damper at guideway 1 (default 6000)
