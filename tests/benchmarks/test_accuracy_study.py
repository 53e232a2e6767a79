"""The accuracy studies' statistics (benchmarks/accuracy.py), on hand-worked seeds."""

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import accuracy  # noqa: E402


def _runs(ar):
    return {
        str(seed): {
            "test_ar_1": a,
            "test_ar_1pct": a + 1,
            "random_test_ar_1": 10.0,
            "val_ar_1_best": a + 5,
        }
        for seed, a in enumerate(ar)
    }


def test_summarise_hand_worked():
    runs = {
        "TransLoc3D": _runs([50.0, 52.0, 54.0]),  # mean 52, sd 2
        "w/o ARF": _runs([40.0, 41.0, 42.0]),  # mean 41, sd 1: -11 against a spread of 3
        "w/o ECA": _runs([51.0, 53.0, 58.0]),  # mean 54, sd sqrt(13): +2 within 2 + sqrt(13)
        "dilated kernels": _runs([60.0, 70.0]),  # two seeds: no verdict
    }
    s = accuracy.summarise(runs)
    ref = s["TransLoc3D"]
    assert ref["test_ar_1"]["mean"] == 52.0 and ref["test_ar_1"]["std"] == pytest.approx(2.0)
    assert "diff_to_reference" not in ref
    assert ref["val_ar_1_best"]["mean"] == 57.0 and ref["test_ar_1pct"]["min"] == 51.0
    a = s["w/o ARF"]
    assert a["diff_to_reference"] == pytest.approx(-11.0)
    assert a["spread_to_exceed"] == pytest.approx(3.0) and a["exceeds_spread"] is True
    e = s["w/o ECA"]
    assert e["test_ar_1"]["std"] == pytest.approx(math.sqrt(13))
    assert e["diff_to_reference"] == pytest.approx(2.0)
    assert e["spread_to_exceed"] == pytest.approx(2 + math.sqrt(13))
    assert e["exceeds_spread"] is False
    d = s["dilated kernels"]
    assert d["diff_to_reference"] == pytest.approx(13.0)
    assert d["spread_to_exceed"] is None and d["exceeds_spread"] is None
    assert d["seeds"] == [0, 1]


def test_single_seed_has_no_spread():
    s = accuracy.summarise({"TransLoc3D": _runs([50.0]), "MinkLoc3D": _runs([60.0])})
    assert s["TransLoc3D"]["test_ar_1"]["std"] is None
    assert s["MinkLoc3D"]["exceeds_spread"] is None


def test_variant_folders_are_distinct():
    for study in accuracy.STUDIES.values():
        labels = list(study[3])
        assert len({accuracy.slug(v) for v in labels}) == len(labels)
        assert accuracy.REFERENCE in labels
