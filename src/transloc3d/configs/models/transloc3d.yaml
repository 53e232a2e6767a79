# TransLoc3D, the paper's network (10.97 M parameters). Every key is a field of
# transloc3d.models.TransLoc3DConfig; see docs/models.md for the ablation switches.
name: transloc3d
voxel_size: 0.01
in_channels: 1
channels: 64
conv0_kernel_size: 5
arf: true
branches: 5
eca: true
reweighting: true
dilated: false
transformer: true
attention_layers: 6
memory_sizes: [256, 128, 128, 64, 64, 64]
heads: 2
feature_size: 512
clusters: 64
output_dim: 256
gating: true
