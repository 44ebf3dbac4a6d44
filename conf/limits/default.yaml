# What a run may cost before it is refused (estimated before any work, pipeline/cost.py)
memory_gib: 4.0     # GiB, the largest array a stage may allocate
hours: 4.0          # h, the estimated wall time of the whole run
announce_s: 60.0    # s, a run expected to take longer says what it expects first
