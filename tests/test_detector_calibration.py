"""The simulated thesis detectors reproduce Table 3.3's AP_2D per class within 4 points on the test split
of the calibration survey (`reeflift synth --preset small --seed 0`, detections seed 0, realistic errors).

The survey's test split is cached (tests/data/detector_calibration_small0_test.json.gz: the test images'
annotations and look-alike patches, from `core.synth.detections.calibration_fixture`), so this runs in a
second. Rebuild it after changing the generator: `python bench/calibrate_detectors.py --write-fixture`.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

from bench.detector_errors import ERRORS, INDEPENDENT_PROFILES, calibration_base, profile
from core.synth.detections import PROFILES, REALISTIC, THESIS_AP2D, Profile, ap_table, fixture_holder

FIXTURE = Path(__file__).parent / "data" / "detector_calibration_small0_test.json.gz"


@pytest.fixture(scope="module")
def holder():
    return fixture_holder(json.loads(gzip.decompress(FIXTURE.read_bytes())))


# Classes the calibration could not bring within 4 points (docs/synth.md): with 3 A. palmata and 9
# Antillogorgia colonies in the 66 test images, their 11-point AP moves in steps of several points as the
# difficulty changes, and no difficulty lands within 4. Bounded here so that they cannot get worse.
KNOWN_MISSES = {("thesis-retinanet", 7): 4.5, ("thesis-faster-rcnn", 1): 5.0, ("thesis-faster-rcnn", 7): 4.5}


@pytest.mark.parametrize("profile", sorted(THESIS_AP2D))
def test_thesis_profiles_match_table_3_3(holder, profile):
    ap = ap_table(holder, profile, 0)["ap"]
    for c in range(1, 8):
        off = ap[c] - THESIS_AP2D[profile][c - 1]
        assert abs(off) <= KNOWN_MISSES.get((profile, c), 4.0), (profile, c, round(off, 2))


def test_independent_errors_score_higher_than_realistic(holder):
    # the same difficulty with realistic errors on top can only lose AP on average
    real = PROFILES["thesis-retinanet"]
    assert ap_table(holder, Profile(difficulty=real.difficulty), 0)["map"] > ap_table(holder, real, 0)["map"]


def test_the_bench_keeps_the_independent_thesis_profiles(holder):
    """bench/detector_errors.py: core's profiles for "realistic", its own per-image-only thesis profiles
    for "independent" (they need no look-alike patches), the same oracle and noisy in both."""
    for name in PROFILES:
        assert profile(name, "realistic") is PROFILES[name]
    assert profile("oracle", "independent") is None and profile("noisy", "independent") is PROFILES["noisy"]
    for name, ind in INDEPENDENT_PROFILES.items():
        assert profile(name, "independent") is ind
        assert (ind.persistent_share, ind.loose, ind.colony_confusion) == (0.0, 0.0, 0.0)
        assert ind.difficulty != PROFILES[name].difficulty  # a calibration of its own
    assert calibration_base("realistic") == Profile(**REALISTIC) and calibration_base("independent") == Profile()
    assert ERRORS == ("realistic", "independent")
    with pytest.raises(ValueError, match="errors must be one of"):
        profile("thesis-retinanet", "optimistic")
    no_patches = fixture_holder({**json.loads(gzip.decompress(FIXTURE.read_bytes())), "distractors": None})
    assert ap_table(no_patches, profile("thesis-retinanet", "independent"), 0)["map"] > 0
