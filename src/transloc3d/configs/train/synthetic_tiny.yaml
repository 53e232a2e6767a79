# The paper's recipe on the `small` synthetic preset, sized for minutes on 2 CPU cores
# (transloc3d synth --out data --preset small). Every key is a field of
# transloc3d.train.config.TrainConfig; override any with key=value on the command line.
model: ../models/transloc3d.yaml
data:
  root: data
  setting: synthetic
  workers: 1
sampler:
  batch_size: 16
  batch_size_limit: 32
  batch_expansion_th: 0.7
  batch_expansion_rate: 1.4
loss: {name: triplet, margin: 0.2, swap: true}
miner: {name: batch_hard}
optim: {name: adam, lr: 0.001, weight_decay: 0.0}
schedule:
  epochs: 30
  milestones: [20]
  gamma: 0.1
augment: {enabled: true}
validation: {every_epochs: 5, metric: ar_1}
checkpoint: {every_steps: 10}
seed: 0
