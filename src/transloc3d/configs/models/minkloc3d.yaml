# MinkLoc3D, the published model (1.06 M parameters). Every key is a field of
# transloc3d.models.MinkLoc3DConfig; see docs/models.md.
name: minkloc3d
voxel_size: 0.01
in_channels: 1
planes: [32, 64, 64]
layers: [1, 1, 1]
num_top_down: 1
conv0_kernel_size: 5
feature_size: 256
block: basic
gem_p: 3.0
