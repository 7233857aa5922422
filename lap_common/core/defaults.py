"""Defaults of the numerical core, importable without numpy or scipy (for the CLI)."""

from __future__ import annotations

from typing import Literal

Splice = Literal["smooth", "hard"]
#: The splices: the project's (default) and the paper's.
SPLICES: tuple[Splice, ...] = ("smooth", "hard")
#: Window extension at both ends of the segment, samples (the paper's).
DEFAULT_WINDOW = 20
#: Deviation that marks a correction when neither region nor flags are given, m.
DEFAULT_THRESHOLD_M = 0.0015
#: Shortest default taper at each end of a smooth splice, as a fraction of the segment.
DEFAULT_TRANSITION_FRACTION = 0.03
#: The approximators by name; the first is the default.
APPROXIMATOR_NAMES: tuple[str, ...] = ("bspline", "lwr")
#: Basis functions (kernels) of a learned DMP.
DEFAULT_KERNELS = 100
#: Orientation deviation that marks a correction (with DEFAULT_THRESHOLD_M, whichever is
#: crossed first), degrees: as many degrees as the position threshold has millimetres.
DEFAULT_THRESHOLD_DEG = 1.5
#: DTW on a pose compares positions (m) and orientations (rotation vector, rad) weighted
#: so that a degree counts as much as a millimetre: 1 mm / (pi / 180 rad), m/rad.
ORIENTATION_WEIGHT_M_PER_RAD = 0.001 * 180.0 / 3.141592653589793
