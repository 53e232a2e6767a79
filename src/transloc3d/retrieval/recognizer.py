"""The place recogniser: a network and a place index, fed with what a robot has.

``add`` and ``query`` take a raw scan in metres in the sensor frame and prepare it exactly as
`prepare-sequence` prepares a submap: brought into the index's frame convention
(``scan_to_frame``: as it is for ``sensor``, turned by the rotation of ``pose`` for ``world``),
then ``preprocess_points`` (crop around the sensor, non-finite points and ground removed,
resampled to 4096 points, scaled into [-1, 1]), with the parameters stored in the index. A scan
that is in the database therefore finds itself at distance 0. ``prepared=True`` says that the
cloud already is a submap in [-1, 1] (a benchmark ``.bin``).

With a match threshold (``PlaceIndex.set_threshold``, or calibrated by `loop-closure`), each
match says whether it is a known place, and :meth:`PlaceRecognizer.recognise` answers "not a
known place" with None.

No CLI code and no global state: a ROS node can hold one recogniser per map.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from transloc3d.data.lidar.frames import scan_to_frame
from transloc3d.data.lidar.preprocess import SubmapPreprocess, preprocess_points
from transloc3d.errors import InputError
from transloc3d.models.checkpoint import config_hash, read_checkpoint, weights_hash
from transloc3d.retrieval.index import EntryMeta, IndexSpec, PlaceIndex, PlaceMatch
from transloc3d.retrieval.index_file import PlaceIndexError


class CloudError(InputError):
    """A point cloud that cannot be embedded (empty, non-finite, nothing left after cropping)."""


@dataclass
class ModelIdentity:
    """What an index records about the network that filled it."""

    model_hash: str
    checkpoint_hash: str
    descriptor_size: int
    model_config: dict


def model_identity(model) -> ModelIdentity:
    """The hashes of a network: from its checkpoint when it was loaded from one, else computed."""
    cfg = model.config.to_dict()
    ck = getattr(model, "checkpoint_hash", None)
    if ck is None:
        state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        ck = weights_hash(cfg, state)
    return ModelIdentity(config_hash(cfg), ck, int(model.descriptor_size), cfg)


class PlaceRecognizer:
    """Embeds clouds with ``model`` and stores or looks them up in ``index``.

    Build one with :meth:`from_checkpoint` (a new index, or an existing one, which must have
    been made by the same checkpoint), then ``add`` places and ``query`` them.
    """

    def __init__(
        self,
        model,
        index: PlaceIndex | None = None,
        *,
        preprocess: SubmapPreprocess | None = None,
        spec: IndexSpec | None = None,
        position_dims: int = 2,
        batch_size: int = 16,
        source: str = "the model",
    ):
        self.model = model.eval()
        self.identity = model_identity(model)
        self.batch_size = batch_size
        if index is None:
            index = PlaceIndex(
                self.identity.descriptor_size,
                model_hash=self.identity.model_hash,
                checkpoint_hash=self.identity.checkpoint_hash,
                spec=spec,
                preprocess=preprocess if preprocess is not None else SubmapPreprocess(),
                position_dims=position_dims,
                model_config=self.identity.model_config,
            )
        else:
            index.check_model(
                self.identity.model_hash,
                self.identity.checkpoint_hash,
                self.identity.descriptor_size,
                source,
            )
            if preprocess is not None and index.preprocess != preprocess:
                raise PlaceIndexError(
                    f"{index._where()}: prepared with {index.preprocess}, not {preprocess}"
                )
        self.index = index

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: str | os.PathLike,
        index: str | os.PathLike | PlaceIndex | None = None,
        *,
        device: str = "cpu",
        **kwargs,
    ) -> PlaceRecognizer:
        """A recogniser of a checkpoint's network, over an index file or object (or a new one)."""
        model = read_checkpoint(checkpoint).build_model(device)
        if index is not None and not isinstance(index, PlaceIndex):
            index = PlaceIndex.load(index)
        kwargs.setdefault("source", f"checkpoint {checkpoint}")
        return cls(model, index, **kwargs)

    @classmethod
    def load(
        cls, index: str | os.PathLike, checkpoint: str | os.PathLike, *, device: str = "cpu", **kw
    ) -> PlaceRecognizer:
        """A saved recogniser: its index file and the checkpoint that built it."""
        return cls.from_checkpoint(checkpoint, PlaceIndex.load(index), device=device, **kw)

    @property
    def preprocess(self) -> SubmapPreprocess | None:
        return self.index.preprocess

    def __len__(self) -> int:
        return len(self.index)

    # --- clouds -------------------------------------------------------------------------------

    def prepare(self, points, prepared: bool = False, name: str = "cloud", pose=None) -> np.ndarray:
        """The submap that is embedded: ``points`` itself if ``prepared``, else the raw scan
        brought into the index's frame (``pose``: the scan's pose, sensor to world, as a 4 x 4,
        3 x 4 or 3 x 3 matrix; needed by a ``world`` index, unused by a ``sensor`` one) and
        through its preprocessing. ``name`` (a file, say) goes into error messages."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise CloudError(f"{name}: expected (n, 3) points, got shape {pts.shape}")
        if len(pts) == 0:
            raise CloudError(f"{name}: the cloud has no points")
        if not np.issubdtype(pts.dtype, np.number):
            raise CloudError(f"{name}: expected numbers, got dtype {pts.dtype}")
        finite = np.isfinite(pts).all(1)
        if prepared:
            if not finite.all():
                raise CloudError(
                    f"{name}: {int((~finite).sum())} of {len(pts)} points are NaN or infinite "
                    "(a prepared submap must be finite)"
                )
            if np.abs(pts).max() > self.model.max_abs_coordinate:
                raise CloudError(
                    f"{name}: coordinates reach {np.abs(pts).max():.3g}, a prepared submap lies "
                    "in [-1, 1] (a raw scan in metres? leave prepared off)"
                )
            return pts.astype(np.float64)
        if not finite.any():
            raise CloudError(f"{name}: all {len(pts)} points are NaN or infinite")
        if self.preprocess is None:
            raise CloudError(
                f"{name}: {self.index._where()} records no preprocessing for raw scans (it was "
                "built from prepared submaps); pass prepared submaps"
            )
        try:
            framed = scan_to_frame(pts, self.preprocess.frame, pose, name)
            return preprocess_points(framed, self.preprocess)
        except ValueError as exc:
            raise CloudError(str(exc) if str(exc).startswith(name) else f"{name}: {exc}") from None

    def describe(self, clouds, prepared: bool = False, names=None, poses=None) -> np.ndarray:
        """(len(clouds), D) descriptors of a list of clouds (see :meth:`prepare`); ``poses``:
        one per cloud, or None."""
        clouds = list(clouds)
        names = list(names) if names is not None else [f"cloud {i}" for i in range(len(clouds))]
        poses = list(poses) if poses is not None else [None] * len(clouds)
        subs = [
            self.prepare(c, prepared, n, p) for c, n, p in zip(clouds, names, poses, strict=True)
        ]
        tensors = [torch.from_numpy(s).float() for s in subs]
        return self.model.embed(tensors, batch_size=self.batch_size).cpu().numpy()

    # --- database -----------------------------------------------------------------------------

    def add(self, points, position, meta=None, prepared: bool = False, pose=None) -> int:
        """Add one place; returns its entry id. ``pose``: see :meth:`prepare`."""
        desc = self.describe([points], prepared, ["cloud to add"], [pose])
        return int(self.index.add(desc, np.asarray(position, float).reshape(1, -1), [meta])[0])

    def add_many(
        self, clouds, positions, metas=None, prepared: bool = False, poses=None
    ) -> np.ndarray:
        """Add several places at once (faster: batched embedding); returns their ids."""
        clouds = list(clouds)
        desc = self.describe(clouds, prepared, poses=poses)
        pos = np.asarray(positions, float).reshape(len(clouds), -1)
        return self.index.add(desc, pos, metas)

    def query(
        self,
        points,
        k: int = 5,
        prepared: bool = False,
        name: str = "query",
        pose=None,
        threshold: float | None = None,
    ) -> list[PlaceMatch]:
        """The k nearest places of one cloud, nearest first; ``pose``: see :meth:`prepare`;
        each match marked known or not by ``threshold`` (default: the index's)."""
        if len(self.index) == 0:
            raise PlaceIndexError(f"{self.index._where()}: the database is empty (0 entries)")
        desc = self.describe([points], prepared, [name], [pose])
        return self.index.query(desc[0], k, threshold)

    def recognise(
        self,
        points,
        prepared: bool = False,
        name: str = "query",
        pose=None,
        threshold: float | None = None,
    ) -> PlaceMatch | None:
        """The known place a cloud shows: its nearest entry if within the match threshold
        (``threshold``, default the index's), else None: not a known place. An index without
        a threshold is refused (there is no way to tell)."""
        if threshold is None and self.index.threshold is None:
            raise PlaceIndexError(
                f"{self.index._where()}: no match threshold, so no way to tell a known place "
                "from an unknown one: pass threshold=, set one (PlaceIndex.set_threshold), or "
                "calibrate one with `transloc3d loop-closure --save-threshold`"
            )
        best = self.query(points, 1, prepared, name, pose, threshold)[0]
        return best if best.known else None

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write the index (with the model's hashes and the preprocessing) atomically."""
        return self.index.save(path)


__all__ = [
    "CloudError",
    "EntryMeta",
    "ModelIdentity",
    "PlaceRecognizer",
    "model_identity",
]
