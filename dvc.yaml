# A tabulated joint law's CSV (joint.table) is not a declared dependency: after editing
# it, `dvc repro --force linearize` (or delete the caches).
# `dvc repro` runs the pipeline stage by stage; each stage is `python -m pipeline stage=NAME`
# with the configuration in conf/ (edit the YAML files there; command-line overrides are
# not seen by DVC). Zarr stores are `persist: true` (the cache and a half-done sweep must
# survive a rerun) and `cache: false` (not copied into .dvc/cache chunk by chunk).
vars:
  - conf/config.yaml:feed
  - conf/store/default.yaml:root

stages:
  linearize:
    cmd: python -m pipeline stage=linearize
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - pipeline/physics/joints.py
      - pipeline/physics/structure.py
      - pipeline/physics/static.py
      - pipeline/physics/cutting.py
      - stages/linearize.py
      - conf/joint              # every joint law file (which one is used: config.yaml's defaults)
    params:
      - conf/config.yaml:       # the whole file: feed, and the defaults list choosing the groups
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/cutting/grooving.yaml:
      - conf/grid/paper.yaml:
          - chip_width
      - conf/lobes/default.yaml:
          - load_step
    outs:
      - ${root}/linearization.zarr:
          persist: true
          cache: false

  lobes:
    cmd: python -m pipeline stage=lobes
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - ${root}/linearization.zarr
      - pipeline/physics/lobes.py
      - pipeline/physics/structure.py
      - stages/lobes.py
    params:
      - conf/cutting/grooving.yaml:
      - conf/grid/paper.yaml:
          - spindle_speed
      - conf/lobes/default.yaml:
    outs:
      - ${root}/lobes.zarr:
          persist: true
          cache: false

  slop:
    cmd: python -m pipeline stage=slop
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - ${root}/lobes.zarr
      - pipeline/physics/slop.py
      - stages/slop.py
    params:
      - conf/config.yaml:
          - feed
      - conf/grid/paper.yaml:
      - conf/slop/default.yaml:
    outs:
      - ${root}/feed-${feed}/slop.zarr:
          cache: false

  figures:
    cmd: python -m pipeline stage=figures
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - ${root}/linearization.zarr
      - ${root}/lobes.zarr
      - ${root}/feed-${feed}/slop.zarr
      - stages/figures.py
      - pipeline/physics
    params:
      - conf/figures/paper.yaml:
    outs:   # files, not the folder: the compare and impact stages add their figures beside these
      - ${root}/feed-${feed}/figures/fig05_linear_lobes.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig06_joint_stiffness.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig10_slop_synthesis.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig16_blim_surface.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig17_feeds.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig18_wide_range.png:
          cache: false

  timedomain:
    cmd: python -m pipeline stage=timedomain
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - pipeline/physics/simulate.py
      - pipeline/physics/joints.py
      - pipeline/physics/structure.py
      - pipeline/cluster.py
      - stages/timedomain.py
      - conf/joint
    params:
      - conf/config.yaml:
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/cutting/grooving.yaml:
      - conf/timedomain/paper.yaml:
    outs:
      - ${root}/feed-${feed}/timedomain.zarr:
          persist: true    # an interrupted sweep resumes where it stopped
          cache: false

  compare:
    cmd: python -m pipeline stage=compare
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - ${root}/linearization.zarr
      - ${root}/feed-${feed}/slop.zarr
      - ${root}/feed-${feed}/timedomain.zarr
      - pipeline/physics/compare.py
      - stages/compare.py
      - stages/compare_figures.py
    outs:
      - ${root}/feed-${feed}/comparison.zarr:
          cache: false
      - ${root}/feed-${feed}/figures/fig13_max_deflection.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig14_slop_vs_timedomain.png:
          cache: false
      - ${root}/feed-${feed}/figures/fig15_chatter_frequency.png:
          cache: false

  impact:
    cmd: python -m pipeline stage=impact
    deps:
      - pipeline/config.py
      - pipeline/store.py
      - pipeline/run.py
      - pipeline/physics/impact.py
      - pipeline/physics/simulate.py
      - stages/impact.py
      - pipeline/physics/joints.py
      - pipeline/physics/structure.py
      - conf/joint
    params:
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/impact/hammer.yaml:
    outs:
      - ${root}/impact.zarr:
          cache: false
      - ${root}/feed-${feed}/figures/fig12_impact_compliance.png:
          cache: false
