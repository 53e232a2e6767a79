"""transloc3d.sparse: a sparse voxel engine in plain PyTorch (no compiled extension).

Why our own: MinkowskiEngine no longer builds on current PyTorch/CUDA, spconv's CPU wheel has no
backward pass, and torchsparse is not on PyPI. The same code runs on CPU and CUDA.

Modules: ``coords`` (packed voxel keys, :class:`CoordinateSet`), ``tensor``
(:class:`SparseTensor`), ``quantize`` (points to voxels), ``kernel_map`` (:class:`KernelMap`),
``maps`` (the maps of each kind of convolution, cached on their sets), ``grid`` and ``search``
(the two map builders), ``neighbors`` (dense tables for im2col), ``schedule`` (GEMM steps and
segment-sum plans), ``sorting``, ``functional`` (:func:`sparse_conv`) and ``nn`` (layers).
"""

from transloc3d.sparse.coords import COORD_LIMIT, CoordinateSet
from transloc3d.sparse.functional import sparse_conv
from transloc3d.sparse.kernel_map import KernelMap, kernel_offsets
from transloc3d.sparse.nn import (
    BatchNorm,
    Linear,
    ReLU,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseSequential,
    conv_bn_relu,
    conv_norm,
    prepare_kernel_maps,
)
from transloc3d.sparse.quantize import collate, quantize
from transloc3d.sparse.tensor import SparseTensor

__all__ = [
    "COORD_LIMIT",
    "BatchNorm",
    "CoordinateSet",
    "KernelMap",
    "Linear",
    "ReLU",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseSequential",
    "SparseTensor",
    "collate",
    "conv_bn_relu",
    "conv_norm",
    "kernel_offsets",
    "prepare_kernel_maps",
    "quantize",
    "sparse_conv",
]
