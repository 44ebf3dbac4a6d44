# SLOP grid of the paper (251 speeds x 91 chip widths)
spindle_speed: {start: 3000.0, stop: 6000.0, step: 12.0}   # rpm
chip_width: {start: 0.5, stop: 5.0, step: 0.05}            # mm
