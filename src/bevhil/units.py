"""Unit conversions used across bevhil (one definition each). SI inside, these at the edges."""

from __future__ import annotations

import math

__all__ = ["RPM_PER_RAD_S", "RAD_S_PER_RPM", "KMH_PER_M_S"]

#: rpm per rad/s: 60 / (2 pi)
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
#: rad/s per rpm: 2 pi / 60
RAD_S_PER_RPM = 2.0 * math.pi / 60.0
#: km/h per m/s
KMH_PER_M_S = 3.6
