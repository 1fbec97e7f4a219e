# Tiny SFCr for CPU smoke runs: sfcrp train-flow flow_tiny --synthetic 32
_base_: default
name: flow_tiny
data:
  n_points: 256
  n_queries: 16
  horizon: 4
  batch_size: 8
  read_threads: 1
sfcr:
  n_groups: 16
  group_size: 8
  pointnet_dims: [32, 64]
  d_model: 32
  n_heads: 4
  n_layers: 2
  mlp_ratio: 2
  horizon: 4
query:
  max_queries: 32
flow_train:
  steps: 400
  log_every: 50
  eval_every: 200
  ckpt_every: 200
  eval_samples: 8
  workdir: runs/flow_tiny
  optim:
    lr: 0.005
    warmup_steps: 20
