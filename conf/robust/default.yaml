# Robust stability (stage=robust, on the time-domain grid): where a locally stable cut still
# chatters after a large enough disturbance (the unsafe zone), and the cuts to recommend
# (docs/model.md, "Robust stability"). The disturbances: the paper's step entry, and the static
# equilibrium on a surface the previous revolution left waved at the cut's critical-lobe chatter
# frequency, amplitude 0 .. max_perturbation.
revolutions: null        # revolutions per start; null: groove_depth / feed, as the sweep
max_perturbation: 2.0    # largest waviness amplitude, in feeds per revolution (2.0: twice the feed,
                         # so the tool leaves the cut)
precision: 0.05          # the critical perturbation is found by bisection to 5 % relative
rho: 0.001               # sustained chatter from a start: A_end >= rho A_0 (not died down: a small
                         # orbit reached from a large start counts) ...
delta: 0.01              # ... and A_end >= (1 - delta) A_prev (not decaying any more)
refine_band: 0.1         # a small start's growth verdict whose A_end / A_prev is within 10 % of 1, ...
refine_band_sustained: 0.25  # ... a large start's whose A_end / A_prev is within 25 % below 1 - delta
                         # (it may still be settling onto an orbit), ...
refine_revolutions: 30   # ... is rerun with 30 revolutions when its start had fewer (at 0.16 mm/rev
                         # a cut lasts 15; 0.04 mm/rev: 60, nothing rerun)
width_margin: 0.10       # a recommended cut stays robustly stable with 10 % more chip width ...
speed_margin: 0.01       # ... and the spindle speed off by +-1 %
reuse_sweep: true        # the step start's verdict from the time-domain sweep when it exists
