"""The thesis detector profiles with per-image ("independent") errors only: the simulated detector before
core's realistic errors (core/synth/detections.py), kept for comparing the two (bench/accuracy.py
`--errors independent`, docs/lifting.md; bench/calibrate_detectors.py `--errors independent` calibrates them).

Core simulates both: a Profile whose realistic fields are off draws per-image errors only. What lives here is
that model's own calibration and the choice between the two by name.
"""
from __future__ import annotations

from core.synth.detections import PROFILES, REALISTIC, Profile

ERRORS = ("realistic", "independent")

# Calibrated per-class difficulty (Vocabulary.default() order): bisection of each class's difficulty on
# [0, 2], 14 steps, common random numbers, 3 rounds, until its AP_2D on the test images of
# `reeflift synth --preset standard --seed 0` (detections seed 0) matched the thesis's Table 3.3 row.
THESIS_RETINANET = (0.081, 0.442, 0.254, 0.291, 0.443, 0.669, 0.323)
THESIS_FASTER_RCNN = (0.117, 1.815, 0.0, 0.501, 0.466, 0.745, 0.318)
INDEPENDENT_PROFILES: dict[str, Profile] = {
    "thesis-retinanet": Profile(difficulty=THESIS_RETINANET),
    "thesis-faster-rcnn": Profile(difficulty=THESIS_FASTER_RCNN),
}


def profile(name: str, errors: str) -> Profile | None:
    """The detector profile `name` (core's PROFILES) with `errors` "realistic" (core's) or "independent"
    (the thesis profiles above; other profiles are the same in both)."""
    if errors not in ERRORS:
        raise ValueError(f"errors must be one of {', '.join(ERRORS)}, not {errors!r}")
    if name not in PROFILES:
        raise KeyError(f"unknown detector profile {name!r} (choose from {', '.join(PROFILES)})")
    if errors == "independent":
        return INDEPENDENT_PROFILES.get(name, PROFILES[name])
    return PROFILES[name]


def calibration_base(errors: str) -> Profile:
    """The profile whose difficulty a calibration searches: core's realistic errors, or per-image ones only."""
    if errors not in ERRORS:
        raise ValueError(f"errors must be one of {', '.join(ERRORS)}, not {errors!r}")
    return Profile(**REALISTIC) if errors == "realistic" else Profile()
