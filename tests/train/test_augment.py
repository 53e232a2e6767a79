"""Every augmentation: shape, statistics within bounds, determinism for a seed."""

from __future__ import annotations

import math

import pytest
import torch

from transloc3d.train import augment as A


def _cloud(seed=0, n=4096):
    return torch.rand((n, 3), generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _g(seed):
    return torch.Generator().manual_seed(seed)


def test_jitter_bounds_and_statistics():
    x = _cloud()
    d = A.jitter(x, _g(1)) - x
    assert d.shape == x.shape
    assert d.abs().max() <= 0.002 + 1e-7
    # N(0, 0.001) clipped (not truncated) at 2 sigma: std = 0.9595 sigma, mean 0
    assert 0.00093 < float(d.std()) < 0.00099 and abs(float(d.mean())) < 5e-5
    assert 0.03 < float((d.abs() > 0.0019999).float().mean()) < 0.06  # P(|N| > 2 sigma) = 0.0455


def test_remove_random_points_share_and_subset():
    x = _cloud()
    sizes = []
    for s in range(200):
        y = A.remove_random_points(x, _g(s))
        assert y.shape[1] == 3 and 4096 - 409 <= y.shape[0] <= 4096
        sizes.append(y.shape[0])
    assert set(map(tuple, y.tolist())) <= set(map(tuple, x.tolist()))
    assert abs(sum(4096 - k for k in sizes) / 200 / 4096 - 0.05) < 0.01  # mean U(0, 0.1)


def test_translate_is_one_shift():
    x = _cloud()
    shifts = torch.stack([(A.translate(x, _g(s)) - x).mean(0) for s in range(500)])
    d = A.translate(x, _g(7)) - x
    assert torch.allclose(d, d[0].expand_as(d), atol=1e-7)
    assert 0.0085 < float(shifts.std()) < 0.0115


def test_erase_cuboid_removes_one_rectangle():
    x = _cloud()
    applied = 0
    for s in range(300):
        y = A.erase_cuboid(x, _g(s))
        if y.shape[0] == x.shape[0]:
            continue
        applied += 1
        kept = set(map(tuple, y.tolist()))
        gone = torch.tensor([p for p in x.tolist() if tuple(p) not in kept])
        span = gone[:, :2].max(0).values - gone[:, :2].min(0).values
        frac = float(span[0] * span[1]) / 4.0  # the xy bounding box is about 2 x 2
        assert frac <= 0.34, frac
        assert 0.005 < len(gone) / 4096 < 0.34  # all heights: about the area share of points
        # nothing that lies inside that rectangle was kept
        lo, hi = gone[:, :2].min(0).values, gone[:, :2].max(0).values
        inside = ((y[:, :2] > lo) & (y[:, :2] < hi)).all(1)
        assert not inside.any()
    assert abs(applied / 300 - 0.4) < 0.08


def test_rotate_z_one_angle_for_the_batch():
    batch = [_cloud(1, 100), _cloud(2, 50)]
    out = A.rotate_z(batch, _g(3))
    angles = []
    for a, b in zip(batch, out, strict=True):
        assert a.shape == b.shape and torch.allclose(a[:, 2], b[:, 2])
        assert torch.allclose(a[:, :2].norm(dim=1), b[:, :2].norm(dim=1), atol=1e-6)
        ang = torch.atan2(b[:, 1], b[:, 0]) - torch.atan2(a[:, 1], a[:, 0])
        ang = torch.remainder(ang + math.pi, 2 * math.pi) - math.pi
        assert float(ang.std()) < 1e-4
        angles.append(float(ang.mean()))
    assert abs(angles[0] - angles[1]) < 1e-5 and abs(math.degrees(angles[0])) <= 5.0
    spread = [
        math.degrees(float(A.rotate_z([torch.tensor([[1.0, 0, 0]])], _g(s))[0][0, 1]))
        for s in range(300)
    ]
    assert max(spread) > 4.0 and min(spread) < -4.0  # sin(a) ~ a: angles fill +-5 degrees


def test_flip_frequencies_and_effect():
    x = _cloud(0, 10)
    counts = {"x": 0, "y": 0, "none": 0}
    for s in range(2000):
        (y,) = A.flip([x], _g(s))
        if torch.equal(y[:, 0], -x[:, 0]):
            assert torch.equal(y[:, 1:], x[:, 1:])
            counts["x"] += 1
        elif torch.equal(y[:, 1], -x[:, 1]):
            assert torch.equal(y[:, [0, 2]], x[:, [0, 2]])
            counts["y"] += 1
        else:
            assert torch.equal(y, x)
            counts["none"] += 1
    assert abs(counts["x"] / 2000 - 0.25) < 0.04 and abs(counts["y"] / 2000 - 0.25) < 0.04


@pytest.mark.parametrize(
    "aug", [A.CloudAugment(), A.jitter, A.remove_random_points, A.translate, A.erase_cuboid]
)
def test_cloud_augmentations_are_deterministic_for_a_seed(aug):
    x = _cloud()
    a, b = aug(x, _g(11)), aug(x, _g(11))
    assert torch.equal(a, b)
    outs = [aug(x, _g(s)) for s in range(5)]
    assert any(not torch.equal(outs[0], o) for o in outs[1:])
    assert a.dtype == x.dtype and a.shape[1] == 3


def test_batch_augment_deterministic_and_keeps_shapes():
    batch = [_cloud(1, 300), _cloud(2, 200)]
    a, b = A.BatchAugment()(batch, _g(5)), A.BatchAugment()(batch, _g(5))
    assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
    assert [t.shape for t in a] == [t.shape for t in batch]
    aug = A.CloudAugment()
    y = aug(batch[0], _g(0))
    assert 0 < y.shape[0] <= 300 and y.abs().max() < 1.1
