# Simulated modal-hammer test (docs/model.md section 8, paper Fig. 12): half-sine pulses at the tool.
# From a light tap (0.75 um at the guideways) to a blow that drives both guideways far past their
# preload deflection x0 = 7 um (2000 N: 31.5 / 28.4 um at guideways 1 / 2). A short blow excites
# both modes and deflects the two alike; a static tool force loads guideway 2 three times more
# (its preload is lost at about 260 N static), so a blow's peak force is not comparable with it.
peak_forces: [50.0, 500.0, 1000.0, 2000.0]   # N, peak force of each pulse
durations: [2.0, 2.0, 2.0, 2.0]              # ms, duration of each pulse (same length as peak_forces)
dt: 5.0e-5       # s, integration step
length: 1.0      # s, record length: the response decays within it (checked)
f_max: 400.0     # Hz, highest frequency of the stored compliance
