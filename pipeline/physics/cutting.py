"""Grooving process (SPEC 3): cutting force, its X-component and the load of a cut.

Units as users give them: Ks in MPa (= N/mm^2), chip width b in mm, feed h in
mm/rev, angle beta in degrees; forces in N.
"""
from __future__ import annotations

import numpy as np


def direction_factor(angle_deg: float) -> float:
    """u = sin(beta): the X-share of the cutting force, and the orientation of
    the transfer function G = u G_xx (the paper's convention, SPEC 3)."""
    return float(np.sin(np.deg2rad(angle_deg)))


def cut_load(chip_width_mm, feed_mm, ks_mpa: float, angle_deg: float):
    """Static tool X-force F_x = u Ks b h in N of a cut with chip width b and feed h."""
    return direction_factor(angle_deg) * ks_mpa * np.asarray(chip_width_mm, dtype=float) * feed_mm
