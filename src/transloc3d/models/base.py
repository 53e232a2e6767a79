"""What every place-recognition network offers: batched forward and ``embed``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from transloc3d.errors import InputError
from transloc3d.modules.segments import split_clouds
from transloc3d.sparse import SparseTensor, collate


class PlaceRecognitionNet(nn.Module):
    """A network mapping a batch of voxelised clouds to one descriptor per cloud.

    ``forward(x, return_aux=False)`` takes a :class:`SparseTensor` from
    :func:`transloc3d.sparse.collate` (features (N, in_channels)) and returns (B, D) descriptors,
    differentiable for training; with ``return_aux=True`` it returns ``(descriptors, aux)`` where
    ``aux`` holds at least ``"local_features"`` (the SparseTensor that is pooled).

    ``eval_chunk_voxels``: in eval mode without gradients, a batch of more input voxels runs as
    consecutive groups of whole clouds of at most that many voxels, as few and as even as
    possible (:func:`~transloc3d.modules.segments.group_clouds`); :meth:`cloud_vectors` runs
    per group and :meth:`head` once on the whole batch. Eval-mode computation is per cloud, so
    the descriptors are the same, and peak memory stops growing with the batch (the default's
    cost: docs/models.md, Design notes). ``None`` turns it off.
    """

    #: About five 4096-point submaps at voxel size 0.01.
    eval_chunk_voxels: int | None = 16384
    #: :meth:`embed` refuses clouds reaching beyond this (the submaps lie in [-1, 1]; training
    #: augmentation moves points a few hundredths beyond): a scan in metres is no submap.
    max_abs_coordinate: float = 1.5
    #: :meth:`embed` refuses clouds of more points than this (16 benchmark submaps' worth): the
    #: networks see a whole cloud at once, so memory grows with its size (measured in
    #: docs/results.md, reliability); a larger cloud is no submap of the benchmark's kind.
    max_points_per_cloud: int = 65536
    #: Set by :func:`transloc3d.models.load_model`: the checkpoint's hash (config and weights).
    checkpoint_hash: str | None = None

    def __init__(self, config):
        super().__init__()
        self.config = config

    def forward(self, x: SparseTensor, return_aux: bool = False) -> Any:
        x = self._input(x)
        chunk = self.eval_chunk_voxels
        if chunk and not return_aux and len(x) > chunk:
            if not self.training and not torch.is_grad_enabled():
                groups = split_clouds(x, chunk)
                return self.head(torch.cat([self.cloud_vectors(g) for g in groups]))
        return self.descriptors(x, return_aux)

    def descriptors(self, x: SparseTensor, return_aux: bool = False) -> Any:
        """The network on one batch (``forward`` minus the input checks and eval chunking)."""
        raise NotImplementedError

    def cloud_vectors(self, x: SparseTensor) -> torch.Tensor:
        """(B, P) per-cloud vectors that :meth:`head` turns into descriptors; eval chunking
        runs this per group of clouds and the head once on the whole batch (default: the
        descriptors themselves)."""
        return self.descriptors(x)

    def head(self, v: torch.Tensor) -> torch.Tensor:
        """Descriptors of the (B, P) :meth:`cloud_vectors` (default: the identity)."""
        return v

    @property
    def descriptor_size(self) -> int:
        raise NotImplementedError

    def _input(self, x: SparseTensor) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise TypeError(
                f"{type(self).__name__} expects a SparseTensor (see transloc3d.sparse.collate), "
                f"got {type(x).__name__}; use .embed() for a list of point clouds"
            )
        if x.num_channels != self.config.in_channels:
            raise InputError(
                f"{type(self).__name__}: input has {x.num_channels} feature channels, "
                f"the config expects in_channels={self.config.in_channels}"
            )
        dtype = self.dtype
        return x if x.dtype == dtype else x.replace(x.feats.to(dtype))

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def embed(
        self, clouds: Sequence[torch.Tensor | np.ndarray], batch_size: int = 32
    ) -> torch.Tensor:
        """(len(clouds), D) descriptors of (n_i, 3) point clouds (coordinates in [-1, 1]).

        Quantises at the config's ``voxel_size`` and batches ``batch_size`` clouds at a time,
        under ``torch.inference_mode()`` and in eval mode (running BN statistics, so each
        descriptor depends on its own cloud only); the previous train/eval mode is restored.
        A cloud with a coordinate beyond :attr:`max_abs_coordinate` is refused: raw metres
        must first become a submap (:func:`transloc3d.data.lidar.preprocess.preprocess_points`);
        so is one of more than :attr:`max_points_per_cloud` points, before any memory is taken.
        """
        clouds = list(clouds)
        if not clouds:
            raise InputError("embed needs at least one cloud")
        for i, c in enumerate(clouds):
            c = torch.as_tensor(c)
            if c.ndim == 2 and len(c) > self.max_points_per_cloud:
                raise InputError(
                    f"cloud {i}: {len(c)} points, more than max_points_per_cloud = "
                    f"{self.max_points_per_cloud} (a submap has 4096): resample it first, e.g. "
                    "with transloc3d.data.lidar.preprocess.preprocess_points"
                )
            if c.numel() and bool(torch.isfinite(c).all()):
                extent = float(c.abs().max())
                if extent > self.max_abs_coordinate:
                    raise InputError(
                        f"cloud {i}: coordinates reach {extent:.3g}, but submaps lie in [-1, 1] "
                        "(raw metres? normalise the scan first, e.g. with "
                        "transloc3d.data.lidar.preprocess.preprocess_points)"
                    )
        if not isinstance(batch_size, int) or batch_size < 1:
            raise InputError(f"batch_size must be a positive int, got {batch_size!r}")
        device = self.device
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                out = []
                for i in range(0, len(clouds), batch_size):
                    chunk = [torch.as_tensor(c).to(device) for c in clouds[i : i + batch_size]]
                    x, _ = collate(chunk, self.config.voxel_size)
                    out.append(self(x))
                return torch.cat(out)
        finally:
            self.train(was_training)
