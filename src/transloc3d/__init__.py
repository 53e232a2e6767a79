"""transloc3d: LiDAR place recognition with TransLoc3D on a pure-PyTorch sparse voxel engine."""

__version__ = "0.1.0"
