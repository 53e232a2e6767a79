"""Layers on :class:`SparseTensor`: convolutions plus thin wrappers of dense feature layers.

Normalisation, activations and linear layers act on the (N, C) feature rows only, so they wrap
``torch.nn`` layers and keep the coordinates (and their cached kernel maps) untouched.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from transloc3d.errors import InputError
from transloc3d.sparse import maps
from transloc3d.sparse.functional import sparse_conv
from transloc3d.sparse.kernel_map import kernel_offsets
from transloc3d.sparse.tensor import SparseTensor

#: Up to this many input channels a stride-1 convolution runs the columns (im2col) evaluation
#: from a dense neighbour table: one gather and one GEMM beat a gather, a GEMM and a sum of
#: 64-wide rows per pair when each pair multiplies only a few numbers (the first layer, 1 -> 64).
COLUMNS_MAX_CHANNELS = 4


class SparseConv3d(nn.Module):
    """3D convolution on sparse voxels with MinkowskiEngine semantics.

    * stride 1: the output lives on the input's voxels; odd kernels are centred there.
    * stride s > 1: the output voxels are ``floor(c / (s * in_stride)) * s * in_stride`` at tensor
      stride ``s * in_stride``; kernel 2 / stride 2 is the non-overlapping 2^3 block convolution.

    ``weight`` has shape (kernel_volume, in_channels, out_channels); row k applies to the input
    voxel at ``out + kernel_offsets()[k] * dilation * in_stride``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
    ):
        super().__init__()
        for name, v in (("kernel_size", kernel_size), ("stride", stride), ("dilation", dilation)):
            if not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be a positive int, got {v!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.stride = stride
        self.dilation = dilation
        self.kernel_volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Weight and bias ~ U(-b, b), b = 1 / sqrt(:meth:`default_fan`): MinkowskiEngine's
        default (0.4 and 0.5 alike), which is also the bound of ``torch.nn.Conv3d``'s default.
        Networks that train from another rule apply it in their own ``reset_parameters``."""
        bound = 1.0 / math.sqrt(self.default_fan())
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def default_fan(self) -> int:
        """The fan of the default initialisation: ``in_channels * kernel_volume``."""
        return self.in_channels * self.kernel_volume

    def kernel_offsets(self) -> torch.Tensor:
        """(kernel_volume, 3) integer offsets, in input-voxel units before dilation, in the order
        of ``weight``'s first dimension."""
        return kernel_offsets(self.kernel_size)

    def kernel_map(self, x: SparseTensor):
        """Output coordinate set and kernel map for input ``x`` (cached on its voxels): a
        :class:`~transloc3d.sparse.neighbors.NeighborTable` for a stride-1 odd kernel on at
        most :data:`COLUMNS_MAX_CHANNELS` input channels, a ``KernelMap`` otherwise."""
        if self.stride == 1:
            k = self.kernel_size
            if k > 1 and k % 2 == 1 and self.in_channels <= COLUMNS_MAX_CHANNELS:
                return x.cset, maps.submanifold_table(x.cset, k, self.dilation)
            return x.cset, maps.submanifold_map(x.cset, k, self.dilation)
        return maps.strided_map(x.cset, self.kernel_size, self.stride, self.dilation)

    def _check_input(self, x) -> None:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.num_channels != self.in_channels:
            raise InputError(
                f"{type(self).__name__}: input has {x.num_channels} channels, "
                f"expected {self.in_channels}"
            )

    def forward(self, x: SparseTensor, affine=None) -> SparseTensor:
        """The convolution; with ``affine=(scale, shift)`` its output times ``scale`` plus
        ``shift`` per channel, folded into the weight and bias (how an eval-mode BatchNorm
        after the layer costs no pass of its own, see :func:`conv_norm`)."""
        return self._convolve(x, *self._folded(affine))

    def _folded(self, affine):
        if affine is None:
            return self.weight, self.bias
        scale, shift = affine
        bias = shift if self.bias is None else torch.addcmul(shift, self.bias, scale)
        return self.weight * scale, bias

    def _convolve(self, x: SparseTensor, weight, bias) -> SparseTensor:
        self._check_input(x)
        out_set, kmap = self.kernel_map(x)
        return SparseTensor(out_set, sparse_conv(x.feats, weight, kmap, bias=bias))

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, dilation={self.dilation}, bias={self.bias is not None}"
        )


class SparseConvTranspose3d(SparseConv3d):
    """Transposed convolution back onto a finer coordinate set (MinkowskiEngine's
    ``MinkowskiConvolutionTranspose``): by default the set the input was downsampled from.

    Output voxel f receives ``x[p] @ W[k]`` from every input voxel p with
    ``f = p + kernel_offsets()[k] * dilation * out_stride``.
    """

    def __init__(self, in_channels, out_channels, kernel_size, stride=2, dilation=1, bias=False):
        if stride < 2:
            raise InputError("SparseConvTranspose3d needs stride >= 2")
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias)

    def default_fan(self) -> int:
        """``out_channels * kernel_volume``: MinkowskiEngine's transposed convolution draws over
        its output side (``reset_parameters(is_transpose=True)``), as ``nn.ConvTranspose3d``."""
        return self.out_channels * self.kernel_volume

    def forward(
        self, x: SparseTensor, out_coords: SparseTensor | None = None, affine=None
    ) -> SparseTensor:
        return self._convolve(x, *self._folded(affine), out_coords)

    def _convolve(self, x, weight, bias, out_coords: SparseTensor | None = None) -> SparseTensor:
        self._check_input(x)
        fine = out_coords.cset if out_coords is not None else x.cset.parent
        if fine is None:
            raise InputError("no finer coordinate set known: pass out_coords")
        if fine.stride * self.stride != x.stride:
            raise InputError(
                f"output stride {fine.stride} x {self.stride} does not match "
                f"input stride {x.stride}"
            )
        kmap = maps.transposed_map(x.cset, fine, self.kernel_size, self.stride, self.dilation)
        return SparseTensor(fine, sparse_conv(x.feats, weight, kmap, bias=bias))


class _FeatureWrapper(nn.Module):
    """Apply a dense (N, C) -> (N, C') layer to the features of a SparseTensor."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.module(x.feats))


class BatchNorm(_FeatureWrapper):
    """BatchNorm over all voxels of the batch (MinkowskiBatchNorm); eval mode uses the running
    statistics, so a cloud's output does not depend on its batch-mates."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__(nn.BatchNorm1d(num_features, eps=eps, momentum=momentum))

    def affine(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """See :func:`batchnorm_affine`."""
        return batchnorm_affine(self.module)


class ReLU(_FeatureWrapper):
    """ReLU on the features of a SparseTensor."""

    def __init__(self, inplace: bool = False):
        super().__init__(nn.ReLU(inplace=inplace))


class Linear(_FeatureWrapper):
    """Per-voxel linear layer (a 1^3 convolution without the kernel map)."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True):
        super().__init__(nn.Linear(in_features, out_features, bias=bias))

    def forward(self, x: SparseTensor, affine=None) -> SparseTensor:
        """The linear map; with ``affine=(scale, shift)`` folded in (see
        :meth:`SparseConv3d.forward`), still one GEMM."""
        if affine is None:
            return x.replace(self.module(x.feats))
        return x.replace(linear_affine(self.module, x.feats, *affine))


def batchnorm_affine(bn: nn.modules.batchnorm._BatchNorm):
    """``(scale, shift)`` with ``bn(y) == y * scale + shift``, or ``None`` when ``bn`` is not a
    fixed affine map (training mode, or no running statistics)."""
    if bn.training or bn.running_mean is None or bn.running_var is None:
        return None
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return scale, shift


def linear_affine(linear: nn.Linear, x: torch.Tensor, scale, shift) -> torch.Tensor:
    """``linear(x) * scale + shift`` as one GEMM with the affine map folded in."""
    bias = shift if linear.bias is None else torch.addcmul(shift, linear.bias, scale)
    return torch.addmm(bias, x, (linear.weight * scale[:, None]).t())


def conv_norm(layer: nn.Module, norm: nn.Module, x: SparseTensor, *args) -> SparseTensor:
    """``norm(layer(x, *args))``. In eval mode an affine BatchNorm folds into ``layer``'s weight
    and bias (one pass fewer over the features), unless the weight outweighs the features it
    produces, where scaling it would cost more than the pass it saves."""
    fold = norm.affine() if isinstance(norm, BatchNorm) else None
    if fold is not None and isinstance(layer, (SparseConv3d, Linear)):
        weight = layer.module.weight if isinstance(layer, Linear) else layer.weight
        if weight.numel() <= len(x) * fold[0].numel():
            return layer(x, *args, affine=fold)
    return norm(layer(x, *args))


class SparseSequential(nn.Sequential):
    """``nn.Sequential`` on sparse tensors that folds every BatchNorm following a convolution or
    linear layer (:func:`conv_norm`); the same modules and parameters as ``nn.Sequential``."""

    def forward(self, x):
        mods = list(self)
        i = 0
        while i < len(mods):
            if i + 1 < len(mods) and isinstance(mods[i + 1], BatchNorm):
                x = conv_norm(mods[i], mods[i + 1], x)
                i += 2
            else:
                x = mods[i](x)
                i += 1
        return x


def prepare_kernel_maps(x: SparseTensor, modules: nn.Module) -> None:
    """Build the kernel maps of the stride-1 convolutions in ``modules`` that run on ``x``'s
    voxels, widest reach first: a narrower kernel then takes its map from a wider one (its
    offsets are a subset) instead of looking its pairs up. For parallel branches of mixed
    kernels on one set, as in TransLoc3D's ARF (its 3^3 map comes from its 5^3 map)."""
    convs = [
        m
        for m in modules.modules()
        if type(m) is SparseConv3d and m.stride == 1 and m.kernel_size > 1
    ]
    for conv in sorted(convs, key=lambda c: (c.kernel_size - 1) // 2 * c.dilation, reverse=True):
        conv.kernel_map(x)


def conv_bn_relu(
    in_channels: int,
    out_channels: int,
    kernel_size: int,
    stride: int = 1,
    dilation: int = 1,
    relu: bool = True,
) -> SparseSequential:
    """The conv -> BN (-> ReLU) unit that the networks stack."""
    layers: list[nn.Module] = [
        SparseConv3d(in_channels, out_channels, kernel_size, stride, dilation),
        BatchNorm(out_channels),
    ]
    if relu:
        layers.append(ReLU(inplace=True))
    return SparseSequential(*layers)
