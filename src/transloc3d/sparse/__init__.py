"""transloc3d.sparse: a sparse voxel engine in plain PyTorch (no compiled extension).

Why our own: MinkowskiEngine no longer builds on current PyTorch/CUDA, spconv's CPU wheel has no
backward pass, and torchsparse is not on PyPI. The same code runs on CPU and CUDA.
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
