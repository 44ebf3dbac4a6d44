# Generated from the stage declarations (stages/*.py) by `python -m pipeline dvc > dvc.yaml`;
# tests/test_dvc.py checks that it is current. Each stage runs alone (alone=true) and records what
# it wrote in <root>/dvc/<stage>.json; the datasets live in the experiment store (README, DVC).

vars:
  - conf/store/default.yaml:root

stages:
  linearize:
    cmd: python -m pipeline stage=linearize alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cutting.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lobes.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/surface.py
      - stages/__init__.py
      - stages/linearize.py
      - conf/joint
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/joint/linear.yaml:
      - conf/joint/tabulated.yaml:
      - conf/lobes/default.yaml:
          - load_step
      - conf/grid/paper.yaml:
          - chip_width
      - conf/timedomain/paper.yaml:
          - chip_width
      - conf/slop/default.yaml:
          - baseline_load
      - conf/cutting/grooving.yaml:
          - ks
          - angle
    outs:
      - ${root}/dvc/linearize.json:
          cache: false

  lobes:
    cmd: python -m pipeline stage=lobes alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cutting.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lobes.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/surface.py
      - stages/__init__.py
      - stages/lobes.py
      - ${root}/dvc/linearize.json
    params:
      - conf/config.yaml:
          - defaults
      - conf/cutting/grooving.yaml:
          - ks
          - angle
      - conf/lobes/default.yaml:
          - f_min
          - f_max
          - df
      - conf/grid/paper.yaml:
          - spindle_speed
    outs:
      - ${root}/dvc/lobes.json:
          cache: false

  slop:
    cmd: python -m pipeline stage=slop alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cutting.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lobes.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/surface.py
      - stages/__init__.py
      - stages/slop.py
      - ${root}/dvc/lobes.json
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/grid/paper.yaml:
          - chip_width
      - conf/slop/default.yaml:
          - baseline_load
    outs:
      - ${root}/dvc/slop.json:
          cache: false

  figures:
    cmd: python -m pipeline stage=figures alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cutting.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lobes.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/plotting/__init__.py
      - pipeline/plotting/paper.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/surface.py
      - stages/__init__.py
      - stages/figures.py
      - ${root}/dvc/slop.json
    params:
      - conf/config.yaml:
          - defaults
      - conf/figures/paper.yaml:
    outs:
      - ${root}/dvc/figures.json:
          cache: false

  timedomain:
    cmd: python -m pipeline stage=timedomain alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/compile.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/cost.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cut.py
      - pipeline/physics/cutting.py
      - pipeline/physics/integrator.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lanes.py
      - pipeline/physics/lobes.py
      - pipeline/physics/peaks.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/physics/window.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/sweep.py
      - pipeline/timedomain.py
      - stages/__init__.py
      - stages/timedomain.py
      - conf/joint
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/joint/linear.yaml:
      - conf/joint/tabulated.yaml:
      - conf/cutting/grooving.yaml:
          - ks
          - angle
      - conf/timedomain/paper.yaml:
          - dt
          - groove_depth
          - spindle_speed
          - chip_width
          - r1
          - r0
          - start
          - kick
          - early_stop
    outs:
      - ${root}/dvc/timedomain.json:
          cache: false

  compare:
    cmd: python -m pipeline stage=compare alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/compile.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/cost.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/compare.py
      - pipeline/physics/cut.py
      - pipeline/physics/cutting.py
      - pipeline/physics/integrator.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lanes.py
      - pipeline/physics/lobes.py
      - pipeline/physics/peaks.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/physics/window.py
      - pipeline/plotting/__init__.py
      - pipeline/plotting/validation.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/surface.py
      - pipeline/sweep.py
      - pipeline/timedomain.py
      - stages/__init__.py
      - stages/compare.py
      - ${root}/dvc/slop.json
      - ${root}/dvc/timedomain.json
    params:
      - conf/config.yaml:
          - defaults
    outs:
      - ${root}/dvc/compare.json:
          cache: false
    metrics:
      - ${root}/dvc/metrics.json:
          cache: false
    plots:
      - ${root}/dvc/boundaries.csv:
          cache: false
          x: spindle_speed_rpm

  impact:
    cmd: python -m pipeline stage=impact alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cutting.py
      - pipeline/physics/impact.py
      - pipeline/physics/integrator.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lobes.py
      - pipeline/physics/peaks.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/plotting/__init__.py
      - pipeline/regions.py
      - pipeline/store.py
      - stages/__init__.py
      - stages/impact.py
      - conf/joint
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/joint/linear.yaml:
      - conf/joint/tabulated.yaml:
      - conf/impact/hammer.yaml:
    outs:
      - ${root}/dvc/impact.json:
          cache: false

  robust:
    cmd: python -m pipeline stage=robust alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/compile.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/cost.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cut.py
      - pipeline/physics/cutting.py
      - pipeline/physics/integrator.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lanes.py
      - pipeline/physics/lobes.py
      - pipeline/physics/peaks.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/physics/window.py
      - pipeline/plotting/__init__.py
      - pipeline/plotting/robust.py
      - pipeline/regions.py
      - pipeline/robust.py
      - pipeline/store.py
      - pipeline/surface.py
      - pipeline/sweep.py
      - pipeline/timedomain.py
      - stages/__init__.py
      - stages/robust.py
      - ${root}/dvc/linearize.json
      - conf/joint
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/joint/linear.yaml:
      - conf/joint/tabulated.yaml:
      - conf/cutting/grooving.yaml:
          - ks
          - angle
          - workpiece_diameter
      - conf/lobes/default.yaml:
          - f_min
          - f_max
          - df
      - conf/timedomain/paper.yaml:
          - dt
          - groove_depth
          - spindle_speed
          - chip_width
          - r1
          - r0
          - kick
      - conf/robust/default.yaml:
          - revolutions
          - max_perturbation
          - precision
          - rho
          - delta
          - refine_band
          - refine_band_sustained
          - refine_revolutions
          - width_margin
          - speed_margin
      - conf/slop/default.yaml:
          - baseline_load
      - conf/figures/paper.yaml:
          - dpi
    outs:
      - ${root}/dvc/robust.json:
          cache: false

  study:
    cmd: python -m pipeline stage=study alone=true
    deps:
      - pipeline/__init__.py
      - pipeline/cluster.py
      - pipeline/config.py
      - pipeline/context.py
      - pipeline/cost.py
      - pipeline/declared.py
      - pipeline/dvc.py
      - pipeline/experiment_store.py
      - pipeline/joint_table.py
      - pipeline/model.py
      - pipeline/physics/__init__.py
      - pipeline/physics/cut.py
      - pipeline/physics/cutting.py
      - pipeline/physics/integrator.py
      - pipeline/physics/jit.py
      - pipeline/physics/joints.py
      - pipeline/physics/kernel_laws.py
      - pipeline/physics/lanes.py
      - pipeline/physics/lobes.py
      - pipeline/physics/peaks.py
      - pipeline/physics/robust.py
      - pipeline/physics/simd.py
      - pipeline/physics/slop.py
      - pipeline/physics/static.py
      - pipeline/physics/structure.py
      - pipeline/physics/window.py
      - pipeline/plotting/__init__.py
      - pipeline/plotting/study.py
      - pipeline/regions.py
      - pipeline/store.py
      - pipeline/study.py
      - pipeline/surface.py
      - pipeline/sweep.py
      - stages/__init__.py
      - stages/study.py
      - conf/joint
    params:
      - conf/config.yaml:
          - defaults
          - feed
      - conf/structure/slide.yaml:
      - conf/joint/hertz.yaml:
      - conf/joint/linear.yaml:
      - conf/joint/tabulated.yaml:
      - conf/cutting/grooving.yaml:
          - ks
          - angle
          - workpiece_diameter
      - conf/grid/paper.yaml:
          - chip_width
          - spindle_speed
      - conf/lobes/default.yaml:
          - f_min
          - f_max
          - df
      - conf/slop/default.yaml:
          - baseline_load
      - conf/study/design.yaml:
      - conf/study/none.yaml:
      - conf/study/preload.yaml:
      - conf/study/sobol.yaml:
      - conf/study/uncertainty.yaml:
      - conf/robust/default.yaml:
          - width_margin
          - speed_margin
    outs:
      - ${root}/dvc/study.json:
          cache: false
