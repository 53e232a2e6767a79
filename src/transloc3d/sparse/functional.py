"""The sparse convolution as an autograd function over a :class:`KernelMap`.

Two ways to evaluate ``out[o] = sum over pairs (i, o, k) of x[i] @ W[k]``, chosen per call by a
cost estimate:

* pairs: per kernel offset, one gather (``index_select``) and one GEMM into reused work buffers,
  and one ``scatter_add_`` per run of offsets (:meth:`KernelMap.scatter_chunks`). Cost grows
  with the number of pairs; the default for wide features.
* columns: an im2col matrix (n_out, kernel_volume * C_in) filled from the map, then one GEMM.
  Cost grows with n_out * kernel_volume; wins when C_in is small (the first convolution, 1 -> 64,
  whose pairs would each scatter a 64-wide row to multiply a single number).

The identity offset of a stride-1 odd kernel is one dense GEMM straight into the output. The
backward pass reuses the same map: the input gradient is the transposed scatter, the weight
gradient one GEMM per offset on the gathered rows.
"""

from __future__ import annotations

import torch

from transloc3d.sparse.kernel_map import KernelMap

# Rough per-element costs (ns) on a 2-core AVX-512 CPU, from benchmarks/sparse_conv.py's
# micro-measurements: a multiply-add in a GEMM, a moved float, a gathered or scattered row.
_NS_FLOP, _NS_FLOAT, _NS_ROW = 1 / 200, 0.4, 12.0


def use_columns(kmap: KernelMap, c_in: int, c_out: int, kernel_volume: int) -> bool:
    """Whether the im2col evaluation is expected to beat the per-offset pairs."""
    pairs = kmap.num_pairs
    cols = kmap.n_out * kernel_volume * c_in
    t_cols = cols * (2 * c_out * _NS_FLOP + _NS_FLOAT)
    t_pairs = pairs * (2 * c_in * c_out * _NS_FLOP + (c_in + 2 * c_out) * _NS_FLOAT + 2 * _NS_ROW)
    return t_cols < t_pairs


def _columns(x: torch.Tensor, kmap: KernelMap, kernel_volume: int) -> torch.Tensor:
    """(n_out, kernel_volume, C_in) im2col matrix: the input row each offset sees, or 0."""
    cols = x.new_zeros(kmap.n_out, kernel_volume, x.shape[1])
    if kmap.identity is not None:
        cols[:, kmap.identity] = x
    for w, rows_in, rows_out in kmap.groups():
        cols[rows_out, w] = x.index_select(0, rows_in)
    return cols


def _scatter_conv(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, n_out: int, transpose_w: bool
) -> torch.Tensor:
    """sum over pairs of x[in] @ W[k] (or W[k]^T) scattered to out rows."""
    c_out = weight.shape[1] if transpose_w else weight.shape[2]
    if kmap.identity is not None:
        w = weight[kmap.identity]
        out = torch.mm(x, w.t() if transpose_w else w)
    else:
        out = x.new_zeros(n_out, c_out)
    if not kmap.pairs:
        return out
    chunks = kmap.scatter_chunks(2)
    gbuf = x.new_empty(kmap.max_group, x.shape[1])
    ybuf = x.new_empty(max(c[2].numel() for c in chunks), c_out)
    for a, b, rows in chunks:
        s = 0
        for w, rows_in, _ in kmap.pairs[a:b]:
            n = rows_in.numel()
            g = torch.index_select(x, 0, rows_in, out=gbuf[:n])
            torch.mm(g, weight[w].t() if transpose_w else weight[w], out=ybuf[s : s + n])
            s += n
        out.scatter_add_(0, rows[:, None].expand(s, c_out), ybuf[:s])
    return out


def _pairs_backward(x, weight, kmap, grad_out, need_x):
    """Weight gradient (and input gradient) in one pass over the groups: the gathered
    output-gradient rows serve both."""
    grad_w = torch.zeros_like(weight)
    grad_x = None
    c_in = x.shape[1]
    if kmap.identity is not None:
        torch.mm(x.t(), grad_out, out=grad_w[kmap.identity])
        if need_x:
            grad_x = torch.mm(grad_out, weight[kmap.identity].t())
    if need_x and grad_x is None:
        grad_x = x.new_zeros(x.shape)
    if not kmap.pairs:
        return grad_x, grad_w
    chunks = kmap.scatter_chunks(1)
    xbuf = x.new_empty(kmap.max_group, c_in)
    gbuf = grad_out.new_empty(kmap.max_group, grad_out.shape[1])
    ybuf = x.new_empty(max(c[2].numel() for c in chunks), c_in) if need_x else None
    for a, b, rows in chunks:
        s = 0
        for w, rows_in, rows_out in kmap.pairs[a:b]:
            n = rows_in.numel()
            xg = torch.index_select(x, 0, rows_in, out=xbuf[:n])
            gg = torch.index_select(grad_out, 0, rows_out, out=gbuf[:n])
            torch.mm(xg.t(), gg, out=grad_w[w])
            if need_x:
                torch.mm(gg, weight[w].t(), out=ybuf[s : s + n])
            s += n
        if need_x:
            grad_x.scatter_add_(0, rows[:, None].expand(s, c_in), ybuf[:s])
    return grad_x, grad_w


def _columns_backward(x, weight, kmap, grad_out, need_x, need_w):
    kv, c_in, c_out = weight.shape
    grad_x = grad_w = None
    if need_w:
        # The columns are rebuilt rather than saved: cheap, and they are kv times the input.
        cols = _columns(x, kmap, kv).view(kmap.n_out, kv * c_in)
        grad_w = torch.mm(cols.t(), grad_out).view(kv, c_in, c_out)
    if need_x:
        gcols = torch.mm(grad_out, weight.view(kv * c_in, c_out).t()).view(kmap.n_out, kv, c_in)
        grad_x = x.new_zeros(x.shape)
        if kmap.identity is not None:
            grad_x += gcols[:, kmap.identity]
        for w, rows_in, rows_out in kmap.groups():
            grad_x.index_add_(0, rows_in, gcols[rows_out, w])
    return grad_x, grad_w


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, kmap: KernelMap, method: str | None) -> torch.Tensor:
        kv, c_in, c_out = weight.shape
        ctx.kmap = kmap
        ctx.columns = use_columns(kmap, c_in, c_out, kv) if method is None else method == "columns"
        ctx.save_for_backward(x, weight)
        if ctx.columns:
            cols = _columns(x, kmap, kv).view(kmap.n_out, kv * c_in)
            return torch.mm(cols, weight.view(kv * c_in, c_out))
        return _scatter_conv(x, weight, kmap, kmap.n_out, transpose_w=False)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        x, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if ctx.columns:
            grad_x, grad_w = _columns_backward(x, weight, kmap, grad_out, need_x, need_w)
        elif need_w:
            grad_x, grad_w = _pairs_backward(x, weight, kmap, grad_out, need_x)
        elif need_x:
            grad_x = _scatter_conv(grad_out, weight, kmap.transposed(), kmap.n_in, transpose_w=True)
            grad_w = None
        else:
            grad_x = grad_w = None
        return grad_x, grad_w, None, None


def sparse_conv(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, method: str | None = None
) -> torch.Tensor:
    """Apply ``weight`` (kernel_volume, C_in, C_out) to features ``x`` (n_in, C_in) over ``kmap``;
    returns (n_out, C_out) features. Differentiable in ``x`` and ``weight``.

    ``method``: ``"pairs"`` or ``"columns"`` forces an evaluation (see the module docstring);
    ``None`` picks the cheaper by :func:`use_columns`.
    """
    if method not in (None, "pairs", "columns"):
        raise ValueError(f"method must be None, 'pairs' or 'columns', got {method!r}")
    if x.dim() != 2 or x.shape[0] != kmap.n_in:
        raise ValueError(f"features must have shape ({kmap.n_in}, C_in), got {tuple(x.shape)}")
    if weight.shape[1] != x.shape[1]:
        raise ValueError(f"features have {x.shape[1]} channels, weight expects {weight.shape[1]}")
    if x.dtype != weight.dtype:
        raise TypeError(f"features are {x.dtype} but the weight is {weight.dtype}")
    if not kmap.pairs and kmap.identity is not None and method is None:
        # Only the centre offset (a 1^3 kernel, or isolated voxels): a plain GEMM, which
        # autograd differentiates without the map machinery.
        return x @ weight[kmap.identity]
    return _SparseConvFunction.apply(x.contiguous(), weight.contiguous(), kmap, method)
