"""Loop closure: a hand-worked sequence, and `transloc3d loop-closure` end to end on a PCD
sequence made by `transloc3d prepare-sequence`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.eval.helpers import make_checkpoint, prepare_street_sequence
from transloc3d.eval.loops import LoopClosureParams, loop_closure
from transloc3d.retrieval.index import PlaceIndex

# Eight scans, 10 s apart, on the x axis (metres); 1-D descriptors.  Window 30 s, 3 m, 20 m.
#   scan  t   x    desc  candidates (t <= t_i - 30)  top-1 (desc distance)  metres  revisit?
#   0     0   0    0.0   -
#   1     10  10   5.0   -
#   2     20  20   10.0  -
#   3     30  1    0.2   0                           0 (0.2)                1       yes (s0)
#   4     40  50   4.5   0, 1                        1 (0.5)                40      no
#   5     50  12   7.5   0, 1, 2                     1 (2.5; ties with 2)   2       yes (s1)
#   6     60  100  0.9   0..3                        3 (0.7)                99      no
#   7     70  25   10.3  0..4                        2 (0.3)                5       no
# Scan 5's tie goes to the earlier scan 1 (2 m: a true loop); scan 2 would be 8 m (left out).
# Scan 7's match lies in the 3-20 m band: as a positive it is neither TP nor FP.
TIMES = np.arange(8) * 10.0
XS = np.array([0, 10, 20, 1, 50, 12, 100, 25], dtype=float)
DESC = np.array([0.0, 5.0, 10.0, 0.2, 4.5, 7.5, 0.9, 10.3])[:, None]
POS = np.stack([XS, np.zeros(8)], axis=1)

#            threshold  TP FP FN TN  precision recall
HAND = [
    (0.2, 1, 0, 1, 3, 1.0, 0.5),
    (0.3, 1, 0, 1, 2, 1.0, 0.5),
    (0.5, 1, 1, 1, 1, 0.5, 0.5),
    (0.7, 1, 2, 1, 0, 1 / 3, 0.5),
    (2.5, 2, 2, 0, 0, 0.5, 1.0),
]


def test_hand_worked_sequence():
    r = loop_closure(DESC, TIMES, POS, LoopClosureParams(30.0, 3.0, 20.0))
    assert r.query_index.tolist() == [3, 4, 5, 6, 7]
    assert r.match_index.tolist() == [0, 1, 1, 3, 2]
    np.testing.assert_allclose(r.descriptor_distance, [0.2, 0.5, 2.5, 0.7, 0.3])
    np.testing.assert_allclose(r.match_distance_m, [1, 40, 2, 99, 5])
    assert r.is_revisit.tolist() == [True, False, True, False, False]
    thr, tp, fp, fn, tn, p, rec = (np.array(c) for c in zip(*HAND, strict=True))
    np.testing.assert_allclose(r.thresholds, thr)
    assert r.true_positives.tolist() == tp.tolist()
    assert r.false_positives.tolist() == fp.tolist()
    assert r.false_negatives.tolist() == fn.tolist()
    assert r.true_negatives.tolist() == tn.tolist()
    np.testing.assert_allclose(r.precision, p)
    np.testing.assert_allclose(r.recall, rec)
    # F1 per threshold: 2/3, 2/3, 1/2, 2/5, 2/3; the first maximum wins.
    assert r.f1_max == pytest.approx(2 / 3)
    assert r.f1_threshold == pytest.approx(0.2)
    assert (r.f1_precision, r.f1_recall) == (1.0, 0.5)
    assert r.recall_at_100_precision == 0.5
    assert r.queries == 5 and r.revisits == 2 and r.scans == 8


def test_the_options_change_the_protocol():
    # A 45 s window: only scans 5, 6, 7 are queries (candidates up to t_i - 45).
    r = loop_closure(DESC, TIMES, POS, LoopClosureParams(45.0, 3.0, 20.0))
    assert r.query_index.tolist() == [5, 6, 7]
    # Scan 5 (t 50) sees only scan 0 (12 m away: no revisit); scan 6 scans 0, 1 (nearest in
    # descriptors: 0); scan 7 scans 0-2 (nearest: 2, 5 m away).
    assert r.match_index.tolist() == [0, 0, 2] and not r.is_revisit.any()
    # A 6 m revisit radius makes scan 7's 5 m match a true loop.
    r = loop_closure(DESC, TIMES, POS, LoopClosureParams(30.0, 6.0, 20.0))
    assert r.is_revisit.tolist() == [True, False, True, False, True]
    assert r.true_positives.tolist() == [1, 2, 2, 2, 3]


def test_no_true_positive_gives_zero_and_no_threshold():
    r = loop_closure(DESC[:5], TIMES[:5], POS[:5])  # queries 3 (1 m, d 0.2) and 4 (40 m)
    assert r.f1_max == pytest.approx(1.0) and r.recall_at_100_precision == 1.0
    pos = POS[:5].copy()
    pos[3] = (10.0, 0.0)  # scan 3 no longer revisits: 10 m from scan 0 is the band
    r = loop_closure(DESC[:5], TIMES[:5], pos)
    assert r.f1_max == 0.0 and r.f1_threshold is None and r.recall_at_100_precision == 0.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="no scan has a scan at least 30 s older"):
        loop_closure(DESC[:3], TIMES[:3], POS[:3])
    with pytest.raises(ValueError, match="time order"):
        loop_closure(DESC, TIMES[::-1], POS)
    with pytest.raises(ValueError, match="non-finite"):
        loop_closure(np.full_like(DESC, np.nan), TIMES, POS)
    with pytest.raises(ValueError, match="same scans"):
        loop_closure(DESC[:4], TIMES, POS)
    with pytest.raises(ValueError, match="not_revisit_m"):
        LoopClosureParams(30.0, 5.0, 4.0)


def test_cli_loop_closure_on_a_prepared_pcd_sequence(tmp_path, cli_main, capsys):
    run_dir, xs, times = prepare_street_sequence(tmp_path, cli_main)
    capsys.readouterr()

    ckpt = make_checkpoint(tmp_path / "m.pt")
    res_json, png = tmp_path / "lc.json", tmp_path / "pr.png"
    args = ["loop-closure", "--checkpoint", str(ckpt), "--sequence", str(run_dir)]
    args += ["--json", str(res_json), "--plot", str(png), "--quiet", "--revisit", "3"]
    assert cli_main(args) == 0
    text = capsys.readouterr().out
    assert ">= 30 s older" in text and "within 3 m" in text and "beyond 20 m" in text
    assert "F1-max" in text and "recall at 100 % precision" in text
    # The frame is stated on the protocol line: the sequence's, sensor by default.
    protocol = next(line for line in text.splitlines() if line.startswith("protocol:"))
    assert "; frame: sensor: each submap in the frame of its own central scan" in protocol
    doc = json.loads(res_json.read_text())
    assert doc["protocol"]["time_window_s"] == 30.0 and doc["scans"] == len(xs)
    assert doc["protocol"]["frame"] == "sensor" and doc["measurable"] is True
    # Queries: scans at least 30 s after the first (t >= 130 s: the way back from x = 60).
    q = np.array(doc["matches"]["query"])
    assert q.tolist() == list(range(6, len(xs)))
    # Revisits, from the poses alone: some scan >= 30 s older within 3 m.
    want = [bool(np.any((times <= times[i] - 30) & (np.abs(xs - xs[i]) <= 3))) for i in q]
    assert doc["matches"]["is_revisit"] == want and doc["revisits"] == sum(want)
    # The curve recomputed from the matches by a loop over thresholds (LoGG3D-Net's counting).
    d = np.array(doc["matches"]["descriptor_distance"])
    m = np.array(doc["matches"]["match_distance_m"])
    match = np.array(doc["matches"]["match"])
    assert (times[match] <= times[q] - 30).all()  # every match is a candidate
    np.testing.assert_allclose(m, np.abs(xs[match] - xs[q]), atol=1e-6)
    rev = np.array(want)
    best = 0.0
    for k, t in enumerate(doc["curve"]["threshold"]):
        pos = d <= t
        tp, fp = int((pos & (m <= 3)).sum()), int((pos & (m > 20)).sum())
        fn = int((~pos & rev).sum())
        assert (doc["curve"]["tp"][k], doc["curve"]["fp"][k], doc["curve"]["fn"][k]) == (tp, fp, fn)
        if tp:
            p, r = tp / (tp + fp), tp / (tp + fn)
            best = max(best, 2 * p * r / (p + r))
    assert doc["f1_max"] == pytest.approx(best)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_loop_closure_names_a_folder_that_is_no_sequence(tmp_path, cli_main, capsys):
    ckpt = make_checkpoint(tmp_path / "m.pt")
    (tmp_path / "empty").mkdir()
    args = ["loop-closure", "--checkpoint", str(ckpt), "--sequence", str(tmp_path / "empty")]
    assert cli_main(args) == 2
    assert str(tmp_path / "empty") in capsys.readouterr().err


def test_cli_loop_closure_without_a_revisit_says_there_is_nothing_to_measure(
    tmp_path, cli_main, capsys
):
    run_dir, _, _ = prepare_street_sequence(tmp_path, cli_main, back=False)  # out only
    capsys.readouterr()
    ckpt = make_checkpoint(tmp_path / "m.pt")
    png = tmp_path / "pr.png"
    args = ["loop-closure", "--checkpoint", str(ckpt), "--sequence", str(run_dir), "--quiet"]
    args += ["--plot", str(png), "--json"]
    assert cli_main([*args, str(tmp_path / "lc.json")]) == 0
    out, err = capsys.readouterr()
    assert "nothing to measure: no query has a true revisit" in out and "F1-max 0" not in out
    assert "plot: not written" in err and not png.exists()
    doc = json.loads((tmp_path / "lc.json").read_text())
    assert doc["measurable"] is False and doc["revisits"] == 0


def test_cli_loop_closure_saves_its_threshold_in_an_index(tmp_path, cli_main, capsys):
    run_dir, xs, _ = prepare_street_sequence(tmp_path, cli_main)
    ckpt = make_checkpoint(tmp_path / "m.pt")
    index = tmp_path / "street.npz"
    build = ["index", "build", "--checkpoint", str(ckpt), "--sequence", str(run_dir)]
    assert cli_main([*build, "--out", str(index), "--quiet"]) == 0
    capsys.readouterr()
    lc = ["loop-closure", "--checkpoint", str(ckpt), "--sequence", str(run_dir), "--quiet"]
    lc_json = ["--json", str(tmp_path / "lc.json")]
    assert cli_main([*lc, *lc_json, "--save-threshold", str(index)]) == 0
    doc = json.loads((tmp_path / "lc.json").read_text())
    saved = PlaceIndex.load(index)
    assert saved.threshold == doc["f1_threshold"] and doc["f1_threshold"] is not None
    assert saved.threshold_source.startswith(f"loop-closure F1-max on {run_dir}")
    assert f"match threshold {doc['f1_threshold']:.4g} (F1-max) saved in" in capsys.readouterr().out
    # Another checkpoint's index cannot take it: its distances mean something else.
    other = make_checkpoint(tmp_path / "o.pt", seed=1)
    other_index = tmp_path / "other.npz"
    build[3] = str(other)
    assert cli_main([*build, "--out", str(other_index), "--quiet"]) == 0
    assert cli_main([*lc, "--save-threshold", str(other_index)]) == 2
    assert "distances of different weights are not comparable" in capsys.readouterr().err


def test_a_sequence_shorter_than_the_window_is_refused_before_any_scan_is_embedded(
    tmp_path, cli_main, capsys, monkeypatch
):
    run_dir, _, times = prepare_street_sequence(tmp_path, cli_main)  # 60 s of scans
    ckpt = make_checkpoint(tmp_path / "m.pt")
    capsys.readouterr()

    def never(*args, **kwargs):
        raise AssertionError("embedded before the check")

    monkeypatch.setattr("transloc3d.eval.descriptors.embed_files", never)
    args = ["loop-closure", "--checkpoint", str(ckpt), "--sequence", str(run_dir), "--quiet"]
    assert cli_main([*args, "--time-window", "90"]) == 2
    err = capsys.readouterr().err
    assert f"{run_dir}: no scan has a scan at least 90 s older (13 scans over 60.0 s)" in err
