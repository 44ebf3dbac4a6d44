# Simulated modal-hammer test (SPEC 7, paper Fig. 12): half-sine pulses at the tool.
# From a light tap that keeps both guideways preloaded to a blow that unloads guideway 2
# (whose preload is lost at a static tool force of about 260 N).
peak_forces: [50.0, 500.0, 1000.0, 2000.0]   # N, peak force of each pulse
durations: [2.0, 2.0, 2.0, 2.0]              # ms, duration of each pulse (same length as peak_forces)
dt: 5.0e-5       # s, integration step
length: 1.0      # s, record length: the response decays within it (checked)
f_max: 400.0     # Hz, highest frequency of the stored compliance
