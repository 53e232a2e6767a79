"""The sparse convolution as an autograd function over a :class:`KernelMap`.

Two ways to evaluate ``out[o] = sum over pairs (i, o, k) of x[i] @ W[k]``, chosen per call by a
cost estimate:

* pairs: per kernel offset (or L2-sized piece of one), one gather (``index_select``) into a
  reused buffer and one GEMM into a product buffer; then one segment sum (``embedding_bag``) per
  run of steps sums every output row's products (:meth:`KernelMap.schedule`). Cost grows with
  the number of pairs; the default for wide features.
* columns: an im2col matrix (n_out, kernel_volume * C_in) gathered through a
  :class:`NeighborTable`, then one GEMM.
  Cost grows with n_out * kernel_volume; wins when C_in is small (the first convolution, 1 -> 64,
  whose pairs would each scatter a 64-wide row to multiply a single number).

The identity offset of a stride-1 odd kernel is one dense GEMM accumulated into the output. The
backward pass reuses the same map: the input gradient is the same kind of sum over the input
rows, the weight gradient one GEMM per offset (accumulated over its pieces) on the gathered
rows.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from transloc3d.errors import InputError
from transloc3d.sparse.kernel_map import KernelMap
from transloc3d.sparse.neighbors import NeighborTable
from transloc3d.sparse.schedule import Run

# Per-element costs (ns) of the cost model: a multiply-add in a GEMM, a moved float, a gathered
# or scattered row (docs/engine.md, "Design notes": the cost model).
_NS_FLOP, _NS_FLOAT, _NS_ROW = 1 / 200, 0.4, 12.0


def use_columns(kmap: KernelMap, c_in: int, c_out: int, kernel_volume: int) -> bool:
    """Whether the im2col evaluation of a ``c_in`` -> ``c_out`` convolution over ``kmap`` (of
    ``kernel_volume`` weight rows) is estimated to take less time than the per-offset pairs:
    the columns' cost grows with n_out * kernel_volume * c_in, the pairs' with the pairs."""
    pairs = kmap.num_pairs
    cols = kmap.n_out * kernel_volume * c_in
    t_cols = cols * (2 * c_out * _NS_FLOP + _NS_FLOAT)
    t_pairs = pairs * (2 * c_in * c_out * _NS_FLOP + (c_in + 2 * c_out) * _NS_FLOAT + 2 * _NS_ROW)
    return t_cols < t_pairs


#: Bytes of the product buffer of one segment-sum run: larger runs are faster (fewer partial sums
#: to add), smaller ones bound the memory a convolution takes on top of its input and output.
PRODUCT_BUFFER_BYTES = 1 << 27

#: Bytes of the rows one GEMM step gathers (or produces) per matrix, so that a step's gathered
#: rows and products stay in a core's L2 cache (docs/engine.md, "Design notes": L2-sized pieces).
PIECE_BYTES = 1 << 19


#: Couples of at most this many rows per group share batched GEMM steps in sums over the
#: output rows (:meth:`KernelMap.schedule`'s ``batch``; docs/engine.md, "Design notes": batched
#: small couples).
BATCH_ROWS = 512


def _chunk_pairs(channels: int) -> int:
    return max(1, PRODUCT_BUFFER_BYTES // (4 * channels))


def _piece_rows(x: torch.Tensor, *channels: int) -> int:
    return max(1, PIECE_BYTES // (x.element_size() * max(channels)))


def _segment_sum(products: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor):
    """Row r of the result: the sum of ``products[order[offsets[r]:offsets[r + 1]]]``."""
    return F.embedding_bag(order, products, offsets, mode="sum")


def _step_weights(weight: torch.Tensor, kmap: KernelMap, transpose: bool) -> torch.Tensor:
    """The weights the schedule's step keys index: (kv, C_in, C_out), or (couples, 2, C_in,
    C_out)."""
    if kmap.couples:
        weight = weight.index_select(0, kmap.weight_rows).view(-1, 2, *weight.shape[1:])
    return weight.transpose(-1, -2) if transpose else weight


def _gemm(a: torch.Tensor, w: torch.Tensor, out: torch.Tensor, m: int) -> None:
    """``out = a @ w`` for one matrix (m = 1), or for both stacked matrices of a couple."""
    if m == 1:
        torch.mm(a, w, out=out)
    else:
        n = a.shape[0] // 2
        torch.bmm(a.view(2, n, a.shape[1]), w, out=out.view(2, n, out.shape[1]))


def _gemm_tn(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor, m: int, add: bool) -> None:
    """``out = a^T @ b`` (``out += a^T @ b`` when ``add``) per matrix (m = 1: one; m = 2: a
    couple's two)."""
    if m == 1:
        if add:
            out.addmm_(a.t(), b)
        else:
            torch.mm(a.t(), b, out=out)
        return
    n = a.shape[0] // 2
    at, bv = a.view(2, n, a.shape[1]).transpose(1, 2), b.view(2, n, b.shape[1])
    if add:
        out.baddbmm_(at, bv)
    else:
        torch.bmm(at, bv, out=out)


def _step_rows(runs: list[Run]) -> int:
    """The most buffer rows one step of ``runs`` fills."""
    return max((step.matrices * step.rows for run in runs for step in run.steps), default=0)


def _pairs_conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    kmap: KernelMap,
    n_out: int,
    transpose_w: bool,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """(bias +) the sum over pairs of x[in] @ W[k] (or W[k]^T), summed into the out rows."""
    c_out = weight.shape[1] if transpose_w else weight.shape[2]
    if not kmap.pairs:
        if kmap.identity is not None:
            w = weight[kmap.identity]
            w = w.t() if transpose_w else w
            return torch.mm(x, w) if bias is None else torch.addmm(bias, x, w)
        return x.new_zeros(n_out, c_out) if bias is None else bias.expand(n_out, c_out).clone()
    out = None
    ws = _step_weights(weight, kmap, transpose_w)
    runs = kmap.schedule(2, _chunk_pairs(c_out), _piece_rows(x, x.shape[1], c_out), BATCH_ROWS)
    gbuf = x.new_empty(_step_rows(runs), x.shape[1])
    pbuf = x.new_empty(max(run.size for run in runs), c_out)
    for run in runs:
        for key, m, a, r, _, rows_in, _ in run.steps:
            n = m * r
            g = torch.index_select(x, 0, rows_in, out=gbuf[:n])
            if isinstance(key, torch.Tensor):  # several small couples, padded to r rows each
                w = ws.index_select(0, key).view(m, *ws.shape[2:])
                torch.bmm(g.view(m, r, -1), w, out=pbuf[a : a + n].view(m, r, c_out))
            else:
                _gemm(g, ws[key], pbuf[a : a + n], m)
        part = _segment_sum(pbuf[: run.size], run.order, run.offsets)
        out = part if out is None else out.add_(part)
    # Accumulating into the sums (beta = 1) spares the GEMM an output of its own.
    if kmap.identity is not None:
        w = weight[kmap.identity]
        out.addmm_(x, w.t() if transpose_w else w)
    return out if bias is None else out.add_(bias)


def _pairs_backward(x, weight, kmap, grad_out, need_x):
    """Weight gradient (and input gradient) in one pass over the steps: the gathered
    output-gradient rows serve both."""
    grad_w = torch.zeros_like(weight)
    grad_x = None
    c_in = x.shape[1]
    if kmap.identity is not None:
        torch.mm(x.t(), grad_out, out=grad_w[kmap.identity])
        if need_x:
            grad_x = torch.mm(grad_out, weight[kmap.identity].t())
    if not kmap.pairs:
        return (x.new_zeros(x.shape) if need_x and grad_x is None else grad_x), grad_w
    # Without an input gradient there is nothing to sum, so no plan to build: one run.
    piece = _piece_rows(x, c_in, grad_out.shape[1])
    if need_x:
        runs = kmap.schedule(1, _chunk_pairs(c_in), piece)
    else:
        runs = kmap.schedule(0, kmap.num_pairs, piece)
    rows = _step_rows(runs)
    xbuf = x.new_empty(rows, c_in)
    gbuf = grad_out.new_empty(rows, grad_out.shape[1])
    pbuf = x.new_empty(max(run.size for run in runs), c_in) if need_x else None
    wt = _step_weights(weight, kmap, transpose=True)
    # A couple's two weight gradients land in a (couples, 2, C_in, C_out) buffer first.
    gw = weight.new_empty(wt.shape[0], 2, *weight.shape[1:]) if kmap.couples else grad_w
    for run in runs:
        for key, m, a, r, first, rows_in, rows_out in run.steps:
            n = m * r
            xg = torch.index_select(x, 0, rows_in, out=xbuf[:n])
            gg = torch.index_select(grad_out, 0, rows_out, out=gbuf[:n])
            _gemm_tn(xg, gg, gw[key], m, add=not first)
            if need_x:
                _gemm(gg, wt[key], pbuf[a : a + n], m)
        if need_x:
            part = _segment_sum(pbuf[: run.size], run.order, run.offsets)
            grad_x = part if grad_x is None else grad_x.add_(part)
    if kmap.couples:
        grad_w.index_copy_(0, kmap.weight_rows, gw.view(-1, *weight.shape[1:]))
    return grad_x, grad_w


def _columns_backward(x, weight, table: NeighborTable, grad_out, need_x, need_w):
    kv, c_in, c_out = weight.shape
    grad_x = grad_w = None
    if need_w:
        # The columns are rebuilt rather than saved: cheap, and they are kv times the input.
        grad_w = torch.mm(table.columns(x).t(), grad_out).view(kv, c_in, c_out)
    if need_x:
        grad_x = table.add_columns(torch.mm(grad_out, weight.view(kv * c_in, c_out).t()))
    return grad_x, grad_w


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, kmap, method: str | None) -> torch.Tensor:
        kv, c_in, c_out = weight.shape
        if isinstance(kmap, NeighborTable):
            ctx.columns = True
        elif method is None:
            ctx.columns = use_columns(kmap, c_in, c_out, kv)
        else:
            ctx.columns = method == "columns"
        if ctx.columns and isinstance(kmap, KernelMap):
            kmap = kmap.neighbor_table(kv, x.device)
        ctx.kmap = kmap
        ctx.save_for_backward(x, weight)
        if ctx.columns:
            cols = kmap.columns(x)
            w = weight.view(kv * c_in, c_out)
            return torch.mm(cols, w) if bias is None else torch.addmm(bias, cols, w)
        return _pairs_conv(x, weight, kmap, kmap.n_out, transpose_w=False, bias=bias)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        x, weight = ctx.saved_tensors
        kmap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        if ctx.columns:
            grad_x, grad_w = _columns_backward(x, weight, kmap, grad_out, need_x, need_w)
        elif need_w:
            grad_x, grad_w = _pairs_backward(x, weight, kmap, grad_out, need_x)
        elif need_x:
            grad_x = _pairs_conv(grad_out, weight, kmap.transposed(), kmap.n_in, transpose_w=True)
            grad_w = None
        else:
            grad_x = grad_w = None
        grad_b = grad_out.sum(0) if need_b else None
        return grad_x, grad_w, grad_b, None, None


def sparse_conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    kmap: KernelMap | NeighborTable,
    method: str | None = None,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """Apply ``weight`` (kernel_volume, C_in, C_out) to features ``x`` (n_in, C_in) over ``kmap``,
    plus ``bias`` (C_out,) if given; returns (n_out, C_out) features. Differentiable in ``x``,
    ``weight`` and ``bias``.

    ``method``: ``"pairs"`` or ``"columns"`` forces an evaluation (see the module docstring);
    ``None`` picks the cheaper by :func:`use_columns`. A :class:`NeighborTable` always runs the
    columns evaluation.
    """
    if method not in (None, "pairs", "columns"):
        raise InputError(f"method must be None, 'pairs' or 'columns', got {method!r}")
    if x.dim() != 2 or x.shape[0] != kmap.n_in:
        raise InputError(f"features must have shape ({kmap.n_in}, C_in), got {tuple(x.shape)}")
    if weight.shape[1] != x.shape[1]:
        raise InputError(f"features have {x.shape[1]} channels, weight expects {weight.shape[1]}")
    if x.dtype != weight.dtype:
        raise TypeError(f"features are {x.dtype} but the weight is {weight.dtype}")
    if bias is not None and bias.shape != (weight.shape[2],):
        raise InputError(f"bias must have shape ({weight.shape[2]},), got {tuple(bias.shape)}")
    if isinstance(kmap, NeighborTable):
        if method == "pairs":
            raise InputError("a NeighborTable runs the columns evaluation only")
        if weight.shape[0] != kmap.kernel_volume:
            raise InputError(
                f"weight has {weight.shape[0]} kernel rows, the table {kmap.kernel_volume}"
            )
    elif not kmap.pairs and kmap.identity is not None and method is None:
        # Only the centre offset (a 1^3 kernel, or isolated voxels): a plain GEMM, which
        # autograd differentiates without the map machinery.
        w = weight[kmap.identity]
        return x @ w if bias is None else torch.addmm(bias, x, w)
    return _SparseConvFunction.apply(x.contiguous(), weight.contiguous(), bias, kmap, method)
