"""Random sparse inputs and a dense-convolution oracle for the engine's tests."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from transloc3d.sparse import SparseTensor


def random_batch(
    seed: int, sizes=(40, 7, 1, 25), box: int = 7, stride: int = 1, channels: int = 3
) -> SparseTensor:
    """Clouds of different sizes: dense-ish blobs, an isolated far voxel, a one-voxel cloud."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b, n in enumerate(sizes):
        c = torch.randint(-box, box, (n * 3, 3), generator=g)
        c = torch.unique(c, dim=0)[:n]
        if n > 5:  # an isolated voxel, far from the rest of its cloud
            c = torch.cat([c, torch.tensor([[3 * box, -3 * box, 2 * box]])])
        rows.append(torch.cat([torch.full((c.shape[0], 1), b), c * stride], 1))
    coords = torch.cat(rows).to(torch.int32)
    # Shuffle: the engine must not rely on the row order it is given.
    coords = coords[torch.randperm(coords.shape[0], generator=g)]
    feats = torch.randn(coords.shape[0], channels, generator=g, dtype=torch.float64)
    return SparseTensor(coords, feats, stride=stride)


def dense_weight(weight: torch.Tensor, k: int) -> torch.Tensor:
    """(k^3, Cin, Cout) -> conv3d's (Cout, Cin, k, k, k), offsets x slowest, z fastest."""
    return weight.permute(2, 1, 0).reshape(weight.shape[2], weight.shape[1], k, k, k)


def dense_conv(x: SparseTensor, weight, k, stride, dilation, out_coords) -> torch.Tensor:
    """Evaluate the convolution with torch's dense conv3d and read it at ``out_coords``."""
    s_in = x.stride
    xyz = x.coords[:, 1:].to(torch.int64)
    step = stride * s_in
    origin = torch.div(xyz.amin(0), step, rounding_mode="floor") * step
    dense, origin = x.to_dense(origin=origin)
    if k % 2:
        p = (k - 1) // 2 * dilation
        pads = (p, p) * 3
    else:
        pads = (0, (k - 1) * dilation) * 3
    out = F.conv3d(F.pad(dense, pads), dense_weight(weight, k), stride=stride, dilation=dilation)
    m = torch.div(out_coords[:, 1:].to(torch.int64) - origin, step, rounding_mode="floor")
    b = out_coords[:, 0].to(torch.int64)
    return out[b, :, m[:, 0], m[:, 1], m[:, 2]]


def dense_conv_transpose(x: SparseTensor, weight, k, stride, dilation, fine) -> torch.Tensor:
    """conv_transpose3d oracle of a transposed conv from ``x`` onto the voxels of ``fine``."""
    s_out = fine.stride
    origin = (
        torch.div(
            torch.minimum(x.coords[:, 1:].amin(0), fine.coords[:, 1:].amin(0)).to(torch.int64),
            x.stride,
            rounding_mode="floor",
        )
        * x.stride
    )
    dense, origin = x.to_dense(origin=origin)
    w = weight.permute(1, 2, 0).reshape(weight.shape[1], weight.shape[2], k, k, k)
    pad = (k - 1) // 2 * dilation if k % 2 else 0
    out = F.conv_transpose3d(dense, w, stride=stride, dilation=dilation)
    m = torch.div(fine.coords[:, 1:].to(torch.int64) - origin, s_out, rounding_mode="floor") + pad
    b = fine.coords[:, 0].to(torch.int64)
    out = F.pad(out, (0, 2 * pad + k * dilation) * 3)
    return out[b, :, m[:, 0], m[:, 1], m[:, 2]]
