"""The paper's training augmentations on torch tensors, each seeded by a ``torch.Generator``.

Per cloud, (n, 3) -> (m, 3), in this order: jitter, random point removal, translation, random
cuboid erasing. Per batch, a list of clouds, one draw for the whole batch (as the reference applies
its batch transform to the stacked batch): rotation about z, then a flip of x or of y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

Generator = torch.Generator | None


def _uniform(g: Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=g))


def jitter(pts: torch.Tensor, g: Generator = None, sigma=0.001, clip=0.002) -> torch.Tensor:
    """Add N(0, sigma) noise clipped to +-clip to every coordinate (the reference code's jitter
    is a no-op by a bug; here it is applied)."""
    noise = torch.randn(pts.shape, generator=g, dtype=pts.dtype, device=pts.device) * sigma
    return pts + noise.clamp_(-clip, clip)


def remove_random_points(pts: torch.Tensor, g: Generator = None, max_fraction=0.1) -> torch.Tensor:
    """Drop a random U(0, max_fraction) share of the points."""
    n = pts.shape[0]
    k = int(n * _uniform(g, 0.0, max_fraction))
    keep = torch.randperm(n, generator=g)[k:].sort().values
    return pts[keep.to(pts.device)]


def translate(pts: torch.Tensor, g: Generator = None, sigma=0.01) -> torch.Tensor:
    """Shift the whole cloud by sigma * N(0, 1) per axis."""
    return pts + torch.randn(3, generator=g, dtype=pts.dtype).to(pts.device) * sigma


def erase_cuboid(
    pts: torch.Tensor, g: Generator = None, p=0.4, area=(0.02, 0.33), aspect=(0.3, 3.3)
) -> torch.Tensor:
    """With probability p remove the points of a random xy rectangle, all heights: its area is a
    U(area) share of the cloud's xy bounding box and its aspect ratio U(aspect)."""
    # Draw everything up front so that the generator advances the same way whether or not the
    # cuboid is applied: reproducibility does not depend on the branch taken.
    u, frac, ratio = float(torch.rand((), generator=g)), _uniform(g, *area), _uniform(g, *aspect)
    cx, cy = float(torch.rand((), generator=g)), float(torch.rand((), generator=g))
    if u >= p or pts.shape[0] == 0:
        return pts
    lo, hi = pts[:, :2].min(0).values, pts[:, :2].max(0).values
    size = hi - lo
    box_area = frac * float(size[0] * size[1])
    w = min(math.sqrt(box_area * ratio), float(size[0]))
    h = min(math.sqrt(box_area / ratio), float(size[1]))
    x0 = float(lo[0]) + cx * (float(size[0]) - w)
    y0 = float(lo[1]) + cy * (float(size[1]) - h)
    inside = (pts[:, 0] >= x0) & (pts[:, 0] <= x0 + w) & (pts[:, 1] >= y0) & (pts[:, 1] <= y0 + h)
    return pts[~inside]


def rotate_z(clouds: list[torch.Tensor], g: Generator = None, max_deg=5.0) -> list[torch.Tensor]:
    """Rotate every cloud of the batch about z by one angle U(-max_deg, max_deg)."""
    a = math.radians(_uniform(g, -max_deg, max_deg))
    c, s = math.cos(a), math.sin(a)
    out = []
    for pts in clouds:
        rot = torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=pts.dtype)
        out.append(pts @ rot.to(pts.device))  # row vectors: p @ R^T with R the rotation by a
    return out


def flip(clouds: list[torch.Tensor], g: Generator = None, p_x=0.25, p_y=0.25):
    """With probability p_x negate x of every cloud, else with p_y negate y (exclusive)."""
    u = float(torch.rand((), generator=g))
    axis = 0 if u < p_x else 1 if u < p_x + p_y else None
    if axis is None:
        return list(clouds)
    sign = torch.ones(3)
    sign[axis] = -1.0
    return [pts * sign.to(pts) for pts in clouds]


@dataclass
class CloudAugment:
    """The per-cloud training augmentation; call as ``aug(points, generator)``."""

    jitter_sigma: float = 0.001
    jitter_clip: float = 0.002
    max_remove: float = 0.1
    translate_sigma: float = 0.01
    erase_p: float = 0.4
    erase_area: tuple[float, float] = (0.02, 0.33)
    erase_aspect: tuple[float, float] = (0.3, 3.3)

    def __call__(self, pts: torch.Tensor, g: Generator = None) -> torch.Tensor:
        pts = jitter(pts, g, self.jitter_sigma, self.jitter_clip)
        pts = remove_random_points(pts, g, self.max_remove)
        pts = translate(pts, g, self.translate_sigma)
        return erase_cuboid(pts, g, self.erase_p, self.erase_area, self.erase_aspect)


@dataclass
class BatchAugment:
    """The per-batch training augmentation; call as ``aug(clouds, generator)``."""

    max_rotation_deg: float = 5.0
    flip_x: float = 0.25
    flip_y: float = 0.25

    def __call__(self, clouds: list[torch.Tensor], g: Generator = None) -> list[torch.Tensor]:
        return flip(rotate_z(clouds, g, self.max_rotation_deg), g, self.flip_x, self.flip_y)
