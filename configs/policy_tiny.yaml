# Tiny FCrP for CPU tests and smoke runs (robot demos only, ground-truth flow, no MP).
_base_: default
name: policy_tiny
data:
  n_points: 256
  horizon: 8
  batch_size: 16
  embodiments: [robot]
  heldout_robot_episodes: 1
  read_threads: 1
query:
  max_queries: 16
fcrp:
  n_crop_points: 64
  horizon: 16
  n_action: 4
  max_offset: 8
  flow_every: 8
  skip_near_grasp: false  # a kept flow would re-plan at offsets 8-12, past max_offset 8
  down_dims: [64, 128]
  n_groups: 4
  point_dims: [16, 32]
  point_out_dim: 16
  proprio_dim: 16
  flow_dim: 16
  step_embed_dim: 16
  use_predicted_flow: false
  mask_point_cloud_p: 0.0
  normalizer_samples: 64
policy_train:
  steps: 400
  log_every: 50
  eval_every: 400
  ckpt_every: 400
  eval_samples: 16
  progress: false
  async_checkpoint: false
  workdir: runs/policy_tiny
  optim:
    lr: 2.0e-3
    warmup_steps: 20
