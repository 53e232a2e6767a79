"""The shared submap preprocessing: hand-worked crops, ground removal, resampling, errors."""

from __future__ import annotations

import numpy as np
import pytest

from transloc3d.data.lidar.preprocess import (
    EmptySubmapError,
    SparseSubmapError,
    SubmapPreprocess,
    clean_points,
    preprocess_points,
    preprocess_with_count,
    remove_ground,
)


def _scene(n_objects=4096, seed=0):
    """Flat ground at z = -1.7 on a 0.5 m grid over +-30 m, and ``n_objects`` points at 1-3 m
    above it within +-20 m; returns (all points, the object points)."""
    rng = np.random.default_rng(seed)
    g = np.arange(-30, 30.01, 0.5)
    gx, gy = np.meshgrid(g, g)
    ground = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.7)]
    objects = np.c_[rng.uniform(-20, 20, (n_objects, 2)), rng.uniform(-0.7, 1.3, n_objects)]
    return np.concatenate([ground, objects]), objects


def test_exactly_n_points_left_is_the_normalised_objects():
    pts, objects = _scene()
    far = np.array([[40.0, 0.0, 0.5], [0.0, -26.0, 1.0], [np.nan, 1.0, 1.0], [1.0, 2.0, np.inf]])
    cloud = preprocess_points(np.concatenate([pts, far]), SubmapPreprocess(), rng=None)
    # 4096 points left: no resampling, order kept; zero mean, largest magnitude exactly 1.
    centred = objects - objects.mean(0)
    assert cloud.shape == (4096, 3) and cloud.dtype == np.float64
    assert np.allclose(cloud, centred / np.abs(centred).max(), atol=1e-12)
    assert np.isclose(np.abs(cloud).max(), 1.0)


def test_crop_is_around_the_centre():
    cfg = SubmapPreprocess(crop=5.0, ground=0.3)
    g = np.arange(-6, 6.01, 0.5)
    ground = np.c_[np.repeat(g, len(g)) + 100.0, np.tile(g, len(g)) + 50.0, np.zeros(g.size**2)]
    pts = np.array(
        [
            [104.9, 45.1, 2.0],  # inside the +-5 m box around (100, 50)
            [105.0, 55.0, 1.0],  # on its corner: kept (<=)
            [105.1, 50.0, 2.0],  # just outside in x
            [100.0, 44.9, 2.0],  # just outside in y
            [100.0, 50.0, 40.0],  # no height limit
        ]
    )
    pts = np.concatenate([ground, pts])
    kept = clean_points(pts, cfg, centre=(100.0, 50.0))
    assert kept.tolist() == [[104.9, 45.1, 2.0], [105.0, 55.0, 1.0], [100.0, 50.0, 40.0]]
    # The default centre is the origin: every point here is outside.
    with pytest.raises(EmptySubmapError, match=r"no points left within \+-5 m"):
        preprocess_points(pts, cfg)


def test_padding_counts_and_seed():
    cfg = SubmapPreprocess(points=64, seed=3, min_points=1)
    pts = np.array([[0, 0, 0.0], [1, 0, 0.0], [0, 1, 0.0], [1, 1, 0.0]])
    pts = np.concatenate([pts, [[0.5, 0.5, 2.0], [0.2, 0.7, 3.0], [0.9, 0.1, 1.0]]])
    cloud, kept = preprocess_with_count(pts, cfg)
    assert kept == 3 and cloud.shape == (64, 3)
    assert len(np.unique(cloud, axis=0)) == 3  # the three points above the ground, repeated
    again = preprocess_points(pts, cfg)  # the default generator is seeded with cfg.seed
    assert np.array_equal(cloud, again)
    other = preprocess_points(pts, cfg, rng=np.random.default_rng(4))
    assert not np.array_equal(cloud, other)
    # By default an eighth of the points must be left: 3 of 64 would be padded 21-fold.
    assert SubmapPreprocess(points=64).min_points == 8 and SubmapPreprocess().min_points == 512
    with pytest.raises(SparseSubmapError, match=r"only 3 points left .* min_points = 8"):
        preprocess_points(pts, SubmapPreprocess(points=64))
    eight = np.concatenate([pts, np.c_[np.linspace(0.1, 0.9, 5), np.full(5, 0.4), np.full(5, 2.5)]])
    assert preprocess_with_count(eight, SubmapPreprocess(points=64))[1] == 8


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 3)), "the cloud is empty"),
        (np.zeros((5, 4)), r"expected an \(n, 3\) array, got shape \(5, 4\)"),
        (np.zeros(3), r"got shape \(3,\)"),
        (np.full((5, 3), np.nan), "no points left"),
        (np.zeros((5, 3)), "no points left"),  # all of it is ground
    ],
)
def test_bad_input_is_refused(points, message):
    with pytest.raises(ValueError, match=message):
        preprocess_points(points, SubmapPreprocess())


def test_config_round_trip_and_refusals():
    cfg = SubmapPreprocess(crop=20, ground=0.25, points=1024, seed=7)
    d = cfg.to_dict()
    assert d == {
        "crop": 20.0,
        "ground": 0.25,
        "ground_cell": 2.0,
        "points": 1024,
        "seed": 7,
        "frame": "sensor",
        "min_points": 128,
    }
    assert SubmapPreprocess.from_dict(d) == cfg
    # Written before the frame was recorded: those submaps were made in the world's axes.
    legacy = {k: v for k, v in d.items() if k not in ("frame", "min_points")}
    assert SubmapPreprocess.from_dict(legacy) == SubmapPreprocess(**legacy, frame="world")
    with pytest.raises(ValueError, match="frame: 'camera' is not a frame convention"):
        SubmapPreprocess(frame="camera")
    with pytest.raises(ValueError, match="min_points: 2000 is not between 1 and points"):
        SubmapPreprocess(points=1024, min_points=2000)
    with pytest.raises(ValueError, match="unknown keys sead, window"):
        SubmapPreprocess.from_dict({**d, "window": 20, "sead": 1})
    with pytest.raises(ValueError, match=r"SubmapPreprocess.points: 4096.5 is not an integer"):
        SubmapPreprocess(points=4096.5)
    with pytest.raises(ValueError, match="must be positive"):
        SubmapPreprocess(crop=0)
    with pytest.raises(ValueError, match="not a finite number"):
        SubmapPreprocess(ground=float("nan"))
    with pytest.raises(AttributeError):
        cfg.crop = 3.0  # frozen


def test_remove_ground_follows_a_slope():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 40, (5000, 2))
    ground = np.c_[xy, 0.1 * xy[:, 0] + rng.normal(0, 0.02, 5000)]  # a 10% slope
    pole = np.c_[np.full((200, 2), 20.0), np.linspace(2.5, 6.0, 200)]
    kept = remove_ground(np.concatenate([ground, pole]), 0.3, 2.0)
    assert len(kept) == 200 and np.allclose(kept[:, :2], 20.0)
