"""Parameter and FLOP counts of a network, for ``transloc3d model-info`` and the benchmark.

FLOPs are 2 x the multiply-accumulates of the GEMM-like work only: every sparse convolution
pair (from its kernel map, so the count reflects the real neighbourhoods), every linear layer
and the GEMMs inside blocks that declare them (``flop_count``: attention, NetVLAD, gating, ECA).
Element-wise work (BN, activations, softmax) is not counted.
"""

from __future__ import annotations

import math
from collections import defaultdict

import torch
from torch import nn

from transloc3d.errors import InputError
from transloc3d.sparse import Linear, SparseConv3d, SparseConvTranspose3d, SparseTensor, collate
from transloc3d.sparse import maps as km


def count_parameters(model: nn.Module, depth: int = 1) -> dict[str, int]:
    """Parameters per module at ``depth`` levels of nesting (``depth=1``: the model's children;
    parameters held directly by a shallower module are listed under its own name), plus
    ``"total"``."""
    counts: dict[str, int] = defaultdict(int)
    for name, p in model.named_parameters():
        parts = name.split(".")
        counts[".".join(parts[: min(depth, len(parts) - 1)]) or "(model)"] += p.numel()
    out = dict(counts)
    out["total"] = sum(p.numel() for p in model.parameters())
    return out


def _own_flops(module: nn.Module, args, output) -> int:
    """FLOPs of the GEMMs a module runs itself (its children are counted on their own)."""
    if isinstance(module, SparseConvTranspose3d):
        x = args[0]
        kmap = km.transposed_map(
            x.cset, output.cset, module.kernel_size, module.stride, module.dilation
        )
        return 2 * kmap.num_pairs * module.in_channels * module.out_channels
    if isinstance(module, SparseConv3d):
        _, kmap = module.kernel_map(args[0])
        return 2 * kmap.num_pairs * module.in_channels * module.out_channels
    if isinstance(module, Linear):  # the wrapper, which may fold a BN into its own GEMM
        lin = module.module
        return 2 * len(args[0]) * lin.in_features * lin.out_features
    if isinstance(module, nn.Linear):
        rows = args[0].numel() // module.in_features
        return 2 * rows * module.in_features * module.out_features
    flop_count = getattr(module, "flop_count", None)
    if callable(flop_count):
        return int(flop_count(args, output))
    return 0


_UNSET = object()


def count_flops(model: nn.Module, x: SparseTensor, depth: int = 1) -> dict[str, int]:
    """FLOPs of one forward pass on the batch ``x``, per module at ``depth`` (as
    :func:`count_parameters`) and ``"total"``; divide by ``x.batch_size`` for a per-cloud
    figure. Runs the forward in eval mode without gradients and restores the mode."""
    counts: dict[str, int] = defaultdict(int)
    handles = []
    # A wrapped nn.Linear is counted by its wrapper (the wrapper's folded path skips it).
    wrapped = {id(m.module) for m in model.modules() if isinstance(m, Linear)}
    for name, module in model.named_modules():
        if id(module) in wrapped:
            continue
        key = ".".join(name.split(".")[:depth]) or "(model)"

        def hook(mod, args, output, key=key):
            counts[key] += _own_flops(mod, args, output)

        handles.append(module.register_forward_hook(hook))
    was_training = model.training
    # Eval chunking splits the batch into groups of clouds: the same FLOPs, but the head would
    # run outside its module's hook.
    chunked = hasattr(model, "eval_chunk_voxels")
    own = model.__dict__.get("eval_chunk_voxels", _UNSET)
    model.eval()
    try:
        if chunked:
            model.eval_chunk_voxels = None
        with torch.no_grad():
            model(x)
    finally:
        model.train(was_training)
        if chunked:
            if own is _UNSET:
                del model.eval_chunk_voxels
            else:
                model.eval_chunk_voxels = own
        for h in handles:
            h.remove()
    out = {k: v for k, v in counts.items() if v}
    out["total"] = sum(out.values())
    return out


def synthetic_cloud(voxels: int = 3500, voxel_size: float = 0.01, seed: int = 0) -> torch.Tensor:
    """(n, 3) float64 points in [-1, 1] on random axis-aligned rectangles (walls and roofs),
    half-covering them, that occupy exactly ``voxels`` voxels: a stand-in for a LiDAR submap
    when counting FLOPs, whose cost depends on surface neighbourhoods, not on the point count."""
    if voxels < 1:
        raise InputError(f"voxels must be positive, got {voxels}")
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    chunks: list[torch.Tensor] = []
    while True:
        centre, size = rand(3) * 1.6 - 0.8, rand(3) * 0.4 + 0.1
        normal = int(torch.randint(0, 3, (1,), generator=g))
        size[normal] = 0.0
        area = float(size.clamp(min=voxel_size).prod() / voxel_size**3)
        pts = centre + (rand(max(int(area / 2), 1), 3) - 0.5) * size
        chunks.append(pts.clamp(-1.0, 1.0 - 1e-9))
        cloud = torch.cat(chunks)
        uniq, inverse = torch.unique(
            torch.floor(cloud / voxel_size).to(torch.int64), dim=0, return_inverse=True
        )
        if uniq.shape[0] >= voxels:
            break
    # Keep the points of the first ``voxels`` distinct voxels, in order of appearance.
    n = cloud.shape[0]
    first = torch.full((uniq.shape[0],), n, dtype=torch.int64)
    first.scatter_reduce_(0, inverse, torch.arange(n), reduce="amin")
    rank = torch.empty_like(first)
    rank[torch.argsort(first)] = torch.arange(first.numel())
    return cloud[rank[inverse] < voxels]


def model_info(
    model: nn.Module, clouds: list[torch.Tensor] | None = None, voxels: int = 3500, depth: int = 1
) -> dict:
    """Parameters per module, FLOPs per cloud (averaged over ``clouds``, default one
    :func:`synthetic_cloud` of ``voxels`` voxels) and descriptor size."""
    cfg = model.config
    if clouds is None:
        clouds = [synthetic_cloud(voxels, cfg.voxel_size)]
    x, _ = collate(clouds, cfg.voxel_size)
    x = x.replace(x.feats.to(next(model.parameters()).dtype))
    flops = count_flops(model, x, depth)
    params = count_parameters(model, depth)
    b = len(clouds)
    with torch.no_grad():
        was_training = model.training
        model.eval()
        _, aux = model(x, return_aux=True)
        model.train(was_training)
    per_cloud = {k: int(math.ceil(v / b)) if b > 1 else v for k, v in flops.items()}
    return {
        "model": cfg.name,
        "parameters": params["total"],
        "parameters_per_module": {k: v for k, v in params.items() if k != "total"},
        "descriptor_size": model.descriptor_size,
        "voxels_per_cloud": len(x) / b,
        "local_voxels_per_cloud": len(aux["local_features"]) / b,
        "flops_per_cloud": per_cloud["total"],
        "flops_per_module": {k: v for k, v in per_cloud.items() if k != "total"},
        "config": cfg.to_dict(),
    }
