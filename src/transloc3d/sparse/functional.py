"""The sparse convolution as an autograd function over a :class:`KernelMap`.

Forward: ``out[o] += x[i] @ W[k]`` for every pair (i, o) of offset k. Each offset runs one gather
(``index_select``), one GEMM and one scatter-add into reused work buffers, so large batches stay
in cache and small ones pay few Python calls. The identity offset of a stride-1 odd kernel is one
dense GEMM straight into the output. Backward reuses the same map: the input gradient is the
transposed scatter, the weight gradient one GEMM per offset on the gathered rows.
"""

from __future__ import annotations

import torch

from transloc3d.sparse.kernel_map import KernelMap


def _max_group(kmap: KernelMap) -> int:
    return max((kmap.ptr[g + 1] - kmap.ptr[g] for g in range(len(kmap.weight_index))), default=0)


def _scatter_conv(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, n_out: int, transpose_w: bool
) -> torch.Tensor:
    """sum over pairs of x[in] @ W[k] (or W[k]^T) scattered to out rows."""
    c_out = weight.shape[1] if transpose_w else weight.shape[2]
    w_of = (lambda w: weight[w].t()) if transpose_w else (lambda w: weight[w])
    if kmap.identity is not None:
        out = torch.mm(x, w_of(kmap.identity))
    else:
        out = x.new_zeros(n_out, c_out)
    m = _max_group(kmap)
    if m == 0:
        return out
    gbuf = x.new_empty(m, x.shape[1])
    ybuf = x.new_empty(m, c_out)
    for w, rows_in, rows_out in kmap.groups():
        n = rows_in.numel()
        g = torch.index_select(x, 0, rows_in, out=gbuf[:n])
        y = torch.mm(g, w_of(w), out=ybuf[:n])
        out.index_add_(0, rows_out, y)
    return out


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.kmap = kmap
        ctx.save_for_backward(x, weight)
        return _scatter_conv(x, weight, kmap, kmap.n_out, transpose_w=False)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        x, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x = grad_w = None
        if need_x:
            grad_x = _scatter_conv(grad_out, weight, kmap.transposed(), kmap.n_in, transpose_w=True)
        if need_w:
            grad_w = torch.zeros_like(weight)
            if kmap.identity is not None:
                torch.mm(x.t(), grad_out, out=grad_w[kmap.identity])
            m = _max_group(kmap)
            if m:
                xbuf = x.new_empty(m, x.shape[1])
                gbuf = grad_out.new_empty(m, grad_out.shape[1])
                for w, rows_in, rows_out in kmap.groups():
                    n = rows_in.numel()
                    xg = torch.index_select(x, 0, rows_in, out=xbuf[:n])
                    gg = torch.index_select(grad_out, 0, rows_out, out=gbuf[:n])
                    torch.mm(xg.t(), gg, out=grad_w[w])
        return grad_x, grad_w, None


def sparse_conv(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Apply ``weight`` (kernel_volume, C_in, C_out) to features ``x`` (n_in, C_in) over ``kmap``;
    returns (n_out, C_out) features. Differentiable in ``x`` and ``weight``."""
    if x.dim() != 2 or x.shape[0] != kmap.n_in:
        raise ValueError(f"features must have shape ({kmap.n_in}, C_in), got {tuple(x.shape)}")
    if weight.shape[1] != x.shape[1]:
        raise ValueError(f"features have {x.shape[1]} channels, weight expects {weight.shape[1]}")
    if x.dtype != weight.dtype:
        raise TypeError(f"features are {x.dtype} but the weight is {weight.dtype}")
    return _SparseConvFunction.apply(x.contiguous(), weight, kmap)
