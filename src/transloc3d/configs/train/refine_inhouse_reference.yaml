# The reference code's refinement, not the paper's: its Oxford block is commented out, so it tunes
# on the in-house U.S. + R.A. runs 5-14 only (outside P5-P10), positives < 12.5 m; the rest as
# refine.yaml. The reference keeps one such fine-tune per in-house test set: say which a number is.
#   transloc3d train --config configs/train/refine_inhouse_reference.yaml --root DATA --out runs/refine_inhouse \
#     checkpoint.init_from=runs/baseline/best.pt
model: ../models/transloc3d.yaml
data:
  root: data
  setting: refine_inhouse
  val_fraction: 0.1
  workers: 4
sampler: {batch_size: 32, batch_size_limit: 256, batch_expansion_th: 0.7, batch_expansion_rate: 1.4}
loss: {name: triplet, margin: 0.2, swap: true}
miner: {name: batch_hard}
optim: {name: adam, lr: 2.0e-5, weight_decay: 0.0}
schedule: {epochs: 50, milestones: [30], gamma: 0.2}
augment: {enabled: true}
validation: {every_epochs: 5, metric: ar_1}
checkpoint: {every_steps: 500, init_from: runs/baseline/best.pt}
seed: 0
device: cuda
