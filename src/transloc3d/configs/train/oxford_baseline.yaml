# The paper's baseline setting (SPEC §3): TransLoc3D on Oxford RobotCar (all runs but the last,
# outside the test regions P1-P4), batch-hard swap triplet loss, dynamic batch 32 -> 256, Adam
# 2e-4 for 200 epochs, x0.1 at 80, 120, 160. Model selection on a validation split of the
# training runs, never on the test set.
#   transloc3d train --config configs/train/oxford_baseline.yaml --root DATA --out runs/baseline
model: ../models/transloc3d.yaml
data:
  root: data
  setting: baseline
  val_fraction: 0.1
  workers: 4
sampler: {batch_size: 32, batch_size_limit: 256, batch_expansion_th: 0.7, batch_expansion_rate: 1.4}
loss: {name: triplet, margin: 0.2, swap: true}
miner: {name: batch_hard}
optim: {name: adam, lr: 2.0e-4, weight_decay: 0.0}
schedule: {epochs: 200, milestones: [80, 120, 160], gamma: 0.1}
augment: {enabled: true}
validation: {every_epochs: 5, metric: ar_1}
checkpoint: {every_steps: 500}
seed: 0
device: cuda
