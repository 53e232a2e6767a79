"""Submap preprocessing shared by `prepare-sequence` and the place recogniser: one function turns
points in metres (a sensor-frame scan, or an accumulated window) into a benchmark submap, so that
a query is prepared exactly as the database it is compared with.

Steps: crop to a +-``crop`` m horizontal box around the centre, drop non-finite points, remove
the ground, refuse what has fewer than ``min_points`` left, resample to exactly ``points`` points
(``fit_exact``), then zero mean and scaled into [-1, 1] (``normalise``). The points are taken in
the submap's frame (``frame``, see ``transloc3d.data.lidar.frames``): ``scan_to_frame`` brings a raw
scan there first.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from transloc3d.data.lidar.frames import FRAMES, LEGACY_FRAME, SENSOR
from transloc3d.errors import InputError


class EmptySubmapError(InputError):
    """Nothing is left of a submap after cropping and ground removal."""


class SparseSubmapError(EmptySubmapError):
    """Fewer than ``min_points`` are left after cropping and ground removal: resampled to 4096,
    the submap would be a few points repeated, and any match it returned would mean nothing."""


@dataclass(frozen=True)
class SubmapPreprocess:
    """Parameters of ``preprocess_points``; stored with every prepared dataset (sequence.json)."""

    crop: float = 25.0  # half-size in metres of the horizontal box around the centre
    ground: float = 0.3  # metres above the local ground estimate that count as ground
    ground_cell: float = 2.0  # metres; the grid on which the local ground is estimated
    points: int = 4096  # points per submap
    seed: int = 0  # seeds the resampling when no generator is given
    frame: str = SENSOR  # the frame convention of the submaps (transloc3d.data.lidar.frames)
    #: Fewer points left than this: refused, not padded (default: an eighth of ``points``).
    min_points: int | None = None

    def __post_init__(self) -> None:
        for name in ("crop", "ground", "ground_cell"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not np.isfinite(v):
                raise InputError(f"SubmapPreprocess.{name}: {v!r} is not a finite number")
            object.__setattr__(self, name, float(v))
        if self.crop <= 0 or self.ground_cell <= 0:
            raise InputError(
                f"SubmapPreprocess: crop ({self.crop}) and ground_cell ({self.ground_cell}) "
                "must be positive"
            )
        if self.ground < 0:
            raise InputError(f"SubmapPreprocess.ground: {self.ground} is negative")
        if self.min_points is None:
            object.__setattr__(self, "min_points", max(1, self.points // 8))
        for name in ("points", "seed", "min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise InputError(f"SubmapPreprocess.{name}: {v!r} is not an integer")
            object.__setattr__(self, name, int(v))
        if self.points < 1:
            raise InputError(f"SubmapPreprocess.points: {self.points} is not positive")
        if not 1 <= self.min_points <= self.points:
            raise InputError(
                f"SubmapPreprocess.min_points: {self.min_points} is not between 1 and points "
                f"({self.points})"
            )
        if self.frame not in FRAMES:
            raise InputError(
                f"SubmapPreprocess.frame: {self.frame!r} is not a frame convention "
                f"({', '.join(FRAMES)})"
            )

    def to_dict(self) -> dict:
        """The parameters as a JSON-ready dict (``from_dict`` reads it back)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> SubmapPreprocess:
        """Parameters from a dict such as ``to_dict`` writes; unknown keys are refused. A dict
        without ``frame`` was written before the convention was recorded, when every submap was
        made in the world's axes: it reads as ``LEGACY_FRAME``."""
        if not isinstance(d, Mapping):
            raise InputError(f"SubmapPreprocess: expected a mapping, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise InputError(
                f"SubmapPreprocess: unknown keys {', '.join(unknown)} "
                f"(known: {', '.join(sorted(known))})"
            )
        return cls(**{"frame": LEGACY_FRAME, **d})


def remove_ground(points: np.ndarray, threshold: float, cell: float) -> np.ndarray:
    """Drop points within ``threshold`` of the local ground: the lowest point of their ``cell``
    metre grid cell (follows slopes, no plane fit needed); a cell whose lowest point is far above
    its neighbours' (a car roof, a canopy with no ground seen below) uses their 3 x 3 minimum."""
    from scipy.ndimage import minimum_filter

    if len(points) == 0:
        return points
    ij = np.floor((points[:, :2] - points[:, :2].min(0)) / cell).astype(np.int64)
    grid = np.full(ij.max(0) + 1, np.inf)
    np.minimum.at(grid, (ij[:, 0], ij[:, 1]), points[:, 2])
    around = minimum_filter(grid, size=3, mode="nearest")
    # Neighbours on a slope lie up to ~cell * slope lower; only a step higher than 1 m marks a
    # cell without ground.
    grid = np.where(grid > around + 1.0, around, grid)
    return points[points[:, 2] > grid[ij[:, 0], ij[:, 1]] + threshold]


def clean_points(points: np.ndarray, cfg: SubmapPreprocess, centre=None) -> np.ndarray:
    """The points ``preprocess_points`` resamples: cropped around ``centre`` (x, y; default the
    origin), finite, ground removed; (m, 3) float64, m >= 0."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points: expected an (n, 3) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise EmptySubmapError("points: the cloud is empty (0 points)")
    if not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"points: expected numbers, got dtype {pts.dtype}")
    pts = pts.astype(np.float64, copy=False)
    ctr = np.zeros(2) if centre is None else np.asarray(centre, dtype=np.float64).ravel()
    if ctr.shape not in ((2,), (3,)) or not np.isfinite(ctr).all():
        raise InputError(f"centre: expected a finite (x, y) or (x, y, z), got {centre!r}")
    # NaN compares False, so the crop also drops non-finite x and y; z is checked explicitly.
    keep = (np.abs(pts[:, :2] - ctr[:2]) <= cfg.crop).all(1) & np.isfinite(pts[:, 2])
    return remove_ground(pts[keep], cfg.ground, cfg.ground_cell)


def preprocess_with_count(
    points: np.ndarray, cfg: SubmapPreprocess, centre=None, rng=None
) -> tuple[np.ndarray, int]:
    """``preprocess_points`` and the number of points left before resampling (fewer than
    ``cfg.points`` means the submap was padded with repeats)."""
    from transloc3d.data.synth.generate import fit_exact, normalise

    kept = clean_points(points, cfg, centre)
    if len(kept) == 0:
        raise EmptySubmapError(
            f"no points left within +-{cfg.crop:g} m of the centre after removing non-finite "
            f"points and the ground ({len(points)} points given)"
        )
    if len(kept) < cfg.min_points:
        raise SparseSubmapError(
            f"only {len(kept)} points left within +-{cfg.crop:g} m of the centre after "
            f"removing non-finite points and the ground ({len(points)} given; at least "
            f"min_points = {cfg.min_points} needed for a submap of {cfg.points})"
        )
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    cloud, _ = fit_exact(kept, cfg.points, rng)
    return normalise(cloud), len(kept)


def preprocess_points(
    points: np.ndarray, cfg: SubmapPreprocess, centre=None, rng=None
) -> np.ndarray:
    """A raw cloud in metres (n, 3) -> the (cfg.points, 3) float64 submap in [-1, 1], exactly as
    `prepare-sequence` writes it. ``centre``: the crop centre (x, y), default the origin (a scan
    in its sensor frame); ``rng``: a numpy Generator, default one seeded with ``cfg.seed``."""
    return preprocess_with_count(points, cfg, centre, rng)[0]
