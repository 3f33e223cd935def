"""Display settings the figures and the text of the report share."""
from __future__ import annotations

import math

#: Half-range of the zoomed deflection panels [mm].
ZOOM_U10_MM = 0.2
#: Right end of the time axis of the nominal-response figures [s].
T_NOMINAL_MAX_S = 1.0
#: Right end of the time axis of the observer's state panels [s].
T_OBSERVER_MAX_S = 0.1
#: Observer signals: label, unit and scale from SI for the figures.
OBSERVER_UNITS = {
    "q": ("q - q0 (ERLS crank angle)", "deg", 180 / math.pi),
    "u1": ("u1 (B x; stands in for the paper's u2)", "um", 1e6),
    "u10": ("u10 (mid-span M y, nodal)", "mm", 1e3),
    "u12": ("u12 (follower rotation at D)", "mrad", 1e3),
    "u10_erls": ("u10_erls (measured output)", "mm", 1e3),
}

