"""The sparse tensor that flows through every network in transloc3d."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from transloc3d.errors import InputError
from transloc3d.sparse.coords import CoordinateSet

#: Up to this many clouds, per-cloud scaling without autograd runs one product per cloud's rows
#: instead of building the (N, C) tensor of every row's factors.
_SPAN_SCALE_MAX_CLOUDS = 16


class SparseTensor:
    """Features on the occupied voxels of a batch of clouds.

    ``coords``: int (N, 4) rows of (batch, x, y, z) in finest-voxel units; at tensor stride ``s``
    the spatial coordinates are multiples of ``s``. ``feats``: (N, C) features, row i belonging to
    voxel i. Tensors on the same voxels share one :class:`CoordinateSet` (and so its cached kernel
    maps): derive them with :meth:`replace` rather than building new ones from coordinates.
    """

    __slots__ = ("cset", "feats")

    def __init__(
        self,
        coords: torch.Tensor | CoordinateSet,
        feats: torch.Tensor,
        stride: int = 1,
        batch_size: int | None = None,
    ):
        cset = coords if isinstance(coords, CoordinateSet) else None
        if cset is None:
            cset = CoordinateSet(coords, stride, batch_size)
        if not isinstance(feats, torch.Tensor):
            raise TypeError(f"feats must be a torch.Tensor, got {type(feats).__name__}")
        if feats.dim() != 2 or feats.shape[0] != len(cset):
            raise InputError(
                f"feats must have shape ({len(cset)}, C) to match the coordinates, "
                f"got {tuple(feats.shape)}"
            )
        if not feats.is_floating_point():
            raise TypeError(f"feats must be floating point, got {feats.dtype}")
        if feats.device != cset.device:
            cset = cset.to(feats.device)
        self.cset = cset
        self.feats = feats

    # -- structure ----------------------------------------------------------------------------
    @property
    def coords(self) -> torch.Tensor:
        return self.cset.coords

    @property
    def stride(self) -> int:
        return self.cset.stride

    @property
    def batch_size(self) -> int:
        """Number of clouds in the batch."""
        return self.cset.batch_size

    @property
    def batch_index(self) -> torch.Tensor:
        return self.cset.batch_index

    @property
    def batch_counts(self) -> torch.Tensor:
        return self.cset.batch_counts

    @property
    def num_channels(self) -> int:
        return self.feats.shape[1]

    @property
    def device(self) -> torch.device:
        return self.feats.device

    @property
    def dtype(self) -> torch.dtype:
        return self.feats.dtype

    def __len__(self) -> int:
        return self.feats.shape[0]

    def __repr__(self) -> str:
        return (
            f"SparseTensor(n={len(self)}, channels={self.num_channels}, stride={self.stride}, "
            f"batch_size={self.batch_size}, dtype={self.dtype}, device={self.device})"
        )

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """A tensor on the same voxels (sharing kernel maps) with new features."""
        return SparseTensor(self.cset, feats)

    def to(self, *args, **kwargs) -> SparseTensor:
        return SparseTensor(self.cset, self.feats.to(*args, **kwargs))

    # -- per-cloud segment operations --------------------------------------------------------
    def cloud_starts(self) -> torch.Tensor | None:
        """(B,) first row of every cloud when each cloud's rows are contiguous and in batch
        order (as :func:`~transloc3d.sparse.collate` and downsampling leave them), else
        ``None``. Cached on the coordinate set."""
        cache = self.cset.cache
        if "cloud_starts" not in cache:
            b, counts = self.batch_index, self.batch_counts
            ordered = b.numel() < 2 or not bool((b[1:] < b[:-1]).any())
            cache["cloud_starts"] = torch.cumsum(counts, 0) - counts if ordered else None
        return cache["cloud_starts"]

    def segment_sum(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """(B, C) sum over each cloud's voxels of ``values`` (default: the features)."""
        v = self.feats if values is None else values
        starts = self.cloud_starts() if v.dim() == 2 else None
        if starts is not None:
            # One bag per cloud: each thread sums whole clouds, where index_add_ runs serially
            # over the rows (docs/engine.md, "Design notes": per-cloud sums).
            rows = torch.arange(v.shape[0], device=v.device)
            return F.embedding_bag(rows, v, starts, mode="sum")
        out = v.new_zeros((self.batch_size, *v.shape[1:]))
        return out.index_add_(0, self.batch_index, v)

    def scale_clouds(self, per_cloud: torch.Tensor) -> torch.Tensor:
        """(N, C) features times their cloud's row of the (B, C) ``per_cloud``."""
        grad = torch.is_grad_enabled() and (self.feats.requires_grad or per_cloud.requires_grad)
        # On a GPU one broadcast product beats a launch per cloud (and the spans' sync).
        spans = not grad and self.device.type == "cpu" and self.batch_size <= _SPAN_SCALE_MAX_CLOUDS
        starts = self.cloud_starts() if spans else None
        if starts is None:
            return self.feats * self.broadcast(per_cloud)
        out = torch.empty_like(self.feats)
        ends = (starts + self.batch_counts).tolist()
        for b, (s, e) in enumerate(zip(starts.tolist(), ends, strict=True)):
            torch.mul(self.feats[s:e], per_cloud[b], out=out[s:e])
        return out

    def segment_mean(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """(B, C) mean over each cloud's voxels."""
        s = self.segment_sum(values)
        n = self.batch_counts.clamp(min=1).to(s.dtype)
        return s / n.view(-1, *([1] * (s.dim() - 1)))

    def segment_max(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """(B, C) max over each cloud's voxels."""
        v = self.feats if values is None else values
        idx = self.batch_index.view(-1, *([1] * (v.dim() - 1))).expand_as(v)
        out = v.new_full((self.batch_size, *v.shape[1:]), float("-inf"))
        return out.scatter_reduce(0, idx, v, reduce="amax", include_self=True)

    def broadcast(self, per_cloud: torch.Tensor) -> torch.Tensor:
        """(N, ...) rows of a (B, ...) per-cloud tensor, one per voxel."""
        return per_cloud.index_select(0, self.batch_index)

    def segment_softmax(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """Softmax over each cloud's voxels (dim 0), separately per channel."""
        v = self.feats if values is None else values
        shifted = v - self.broadcast(self.segment_max(v).detach())
        e = shifted.exp()
        return e / self.broadcast(self.segment_sum(e))

    def segment_normalize(self, values: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
        """Divide by the sum over each cloud's voxels, per channel (external attention's second
        normalisation): ``v / (eps + sum_cloud v)``."""
        return values / (eps + self.broadcast(self.segment_sum(values)))

    def split(self, values: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Per-cloud lists of rows of ``values`` (default: features), in row order."""
        v = self.feats if values is None else values
        order = torch.argsort(self.batch_index, stable=True)
        return list(torch.split(v[order], self.batch_counts.tolist()))

    # -- dense conversion (for tests and visualisation) ---------------------------------------
    def to_dense(
        self, origin: torch.Tensor | None = None, shape: tuple[int, int, int] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Dense (B, C, X, Y, Z) grid in units of the tensor stride, and its origin (3,) in finest
        units. Empty voxels are 0."""
        xyz = self.coords[:, 1:].to(torch.int64)
        s = self.stride
        if origin is None:
            origin = torch.div(xyz.amin(0), s, rounding_mode="floor") * s
        origin = origin.to(torch.int64).to(xyz.device)
        u = torch.div(xyz - origin, s, rounding_mode="floor")
        if bool((u < 0).any()):
            raise InputError("origin lies above some voxel coordinates")
        if shape is None:
            shape = tuple(int(v) + 1 for v in u.amax(0))
        elif any(int(u[:, a].max()) >= shape[a] for a in range(3)):
            raise InputError(f"voxels fall outside a dense grid of shape {shape}")
        dense = self.feats.new_zeros(self.batch_size, self.num_channels, *shape)
        dense[self.batch_index, :, u[:, 0], u[:, 1], u[:, 2]] = self.feats
        return dense, origin

    @classmethod
    def from_dense(
        cls,
        dense: torch.Tensor,
        origin: torch.Tensor | None = None,
        stride: int = 1,
        mask: torch.Tensor | None = None,
    ) -> SparseTensor:
        """Sparse tensor of the voxels of a dense (B, C, X, Y, Z) grid where ``mask`` (B, X, Y, Z)
        is true (default: any non-zero channel)."""
        if dense.dim() != 5:
            raise InputError(f"dense must be (B, C, X, Y, Z), got {tuple(dense.shape)}")
        if mask is None:
            mask = (dense != 0).any(1)
        idx = mask.nonzero()
        if idx.shape[0] == 0:
            raise InputError("the dense grid has no occupied voxel")
        if origin is None:
            origin = torch.zeros(3, dtype=torch.int64)
        coords = idx.clone()
        coords[:, 1:] = idx[:, 1:] * stride + origin.to(idx.device).to(torch.int64)
        feats = dense.permute(0, 2, 3, 4, 1)[mask]
        return cls(coords.to(torch.int32), feats, stride=stride, batch_size=dense.shape[0])
