# What the paper figures show
feeds: [0.02, 0.04, 0.08, 0.16]    # mm/rev, Fig. 17
fig5_load: 50.0                    # N, Fig. 5 linear lobes at this load
fig10_chip_widths: [2.0, 3.5, 5.0] # mm, Fig. 10 per-load lobe diagrams (245 N and 350 N at 0.04 mm/rev)
wide_speed: {start: 1000.0, stop: 12000.0, step: 11.0}   # rpm, Fig. 18 (a step that divides the range)
dpi: 120
