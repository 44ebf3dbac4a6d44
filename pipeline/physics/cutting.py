"""Grooving (orthogonal cutting with feed per revolution): the cutting force,
its X-component and the static load of a cut. SI units.

The cutting force of a chip of width b and thickness h is ``F_c = Ks b h``;
its X-component, which loads the structure and modulates the chip, is
``F_x = u F_c`` with the direction factor ``u = sin(beta)`` (the paper's
convention: its Fig. 10 labels b = 3.5 mm at h = 0.04 mm/rev as 245 N). The
same factor orients the transfer function of the lobes, ``G = u G_xx``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import ParameterError


@dataclass(frozen=True)
class Cutting:
    ks: float  # N/m^2, specific cutting force
    direction: float  # u = sin(beta), the X-share of the cutting force

    def __post_init__(self):
        if not (np.isfinite(self.ks) and 0 < self.ks <= 1e11):
            raise ParameterError("ks", f"{self.ks!r} N/m^2: must be > 0 and at most 1e11 N/m^2 (100 GPa)")
        if not (np.isfinite(self.direction) and 0 < self.direction < 1):
            raise ParameterError("angle", f"direction factor {self.direction!r}: must be in (0, 1)")

    def load(self, chip_width, feed):
        """Static tool X-force (N) of cuts of chip width ``chip_width`` (m) at
        feed ``feed`` (m/rev): ``u Ks b h``."""
        return self.direction * self.ks * np.asarray(chip_width, dtype=float) * feed

    def gain(self, chip_width):
        """Cutting stiffness of the chip thickness along X, ``u Ks b`` (N/m)."""
        return self.direction * self.ks * np.asarray(chip_width, dtype=float)
