# Primary configuration: the paper's defaults. Every key can be overridden on the
# command line, e.g. `python -m pipeline feed=0.16`; `-m` runs a sweep over any keys.
defaults:
  - config_schema          # typed schema (pipeline/config.py): unknown keys and wrong types are refused
  - structure: slide       # rigid slide on two guideways (paper Table 1)
  - joint: hertz           # joint law: hertz | linear | tabulated (each its own keys)
  - cutting: grooving      # Ks and cutting-force angle (paper Table 2)
  - grid: paper            # SLOP grid: spindle speed x chip width
  - lobes: default         # frequency grid and load step of the lobe cache
  - slop: default          # linear baseline
  - figures: paper         # which feeds/loads the paper figures show
  - timedomain: paper      # nonlinear time-domain sweep
  - impact: hammer         # simulated hammer pulses (Fig. 12)
  - robust: default        # robust stability: the unsafe zone (docs/model.md, "Robust stability")
  - cluster: local         # dask cluster for the sweeps
  - store: default         # where the experiment store is
  - limits: default        # what a run may cost before it is refused
  - study: none             # a design or uncertainty study, run by `stage=study study=NAME` (docs/studies.md)
  - override hydra/job_logging: stdout
  - override hydra/hydra_logging: disabled
  - _self_

feed: 0.04                 # feed per revolution, mm/rev
stage: all                 # all, or one stage (it brings what it needs up to date first)
alone: false               # true: run only `stage` (DVC does); its inputs must exist

hydra:
  job:
    chdir: false           # relative paths mean the repository root
  output_subdir: null      # no .hydra/ folders
  run:
    dir: .                 # run in place: with output_subdir null Hydra writes nothing
  sweep:
    dir: multirun          # Hydra's multirun.yaml only (git-ignored); results go to the experiment store
    subdir: .
  callbacks:
    summary:               # every job's closing line at the end of a multirun
      _target_: pipeline.run.MultirunSummary
