# `sfcrp main quickstart`: the whole pipeline, small enough for a laptop CPU (~5-8 min on 2 cores).
# Pick Bowl: 4 robot demos on each seen setting #0-#3 and 4 human videos on each of #0-#6; a tiny
# SFCr and FCrP trained for 4,000 steps each. Same code as the full run (`sfcrp main main`).
_base_: default
name: quickstart
main:
  workdir: runs/quickstart
  predict_batch_size: 32
sim:
  batch_size: 8
  n_tracks: 256
  demo_jobs:
    - pick_bowl:robot:robot:4
    - pick_bowl:human:all:4
    - pick_bowl:robot:all:1:test  # held out: SFCr's ADE / FDE on every setting, #4-#6 included
data:
  n_points: 1024
  n_queries: 16
  # flow horizon: half the paper's 32 like the policy's lengths below. At 8 (a quarter) the
  # flow showed too little of the motion ahead: 9-11/32 seen over two seeds against 22-25/32
  # at 16 (README, "Quickstart")
  horizon: 16
  batch_size: 16
  heldout_robot_episodes: 0  # the test-split demos above are the held-out set
  read_threads: 1
query:
  max_queries: 32
sfcr:
  loss: l2  # departure from the paper's L1, as in configs/main.yaml (README "Departures")
  offset_scale: 0.1
  n_groups: 32
  group_size: 16
  pointnet_dims: [32, 64]
  d_model: 64
  n_heads: 4
  n_layers: 2
  mlp_ratio: 2
  horizon: 16
fcrp:
  n_crop_points: 128
  # the paper's cadence at half its lengths (H 48, offsets < 32, flow every 16, 8 actions):
  # re-plans at offsets 0 and 4, and 8 and 12 after a flow kept near the grasp, all trained
  horizon: 24
  n_action: 4
  max_offset: 16
  flow_every: 8
  # departure (README "Departures"): actions measured from the flow's effector trajectory, so
  # the policy follows a flow towards the new bowl positions #4 and #5 instead of heading for
  # the seen ones: unseen 25/72 -> 33/72 over three seeds, #4 + #5 7/48 -> 18/48
  action_anchor: flow
  down_dims: [64, 128]
  n_groups: 4
  point_dims: [16, 32]
  point_out_dim: 16
  proprio_dim: 16
  flow_dim: 16
  step_embed_dim: 16
  normalizer_samples: 64
flow_train:
  steps: 4000
  log_every: 100
  eval_every: 1000
  ckpt_every: 1000
  eval_samples: 32
  optim:
    lr: 3.0e-3
    warmup_steps: 20
policy_train:
  steps: 4000
  log_every: 100
  eval_every: 1000
  ckpt_every: 1000
  eval_samples: 8
  optim:
    lr: 2.0e-3
    warmup_steps: 20
eval:
  trials: 8  # per Pick Bowl setting #0-#6: 56 closed-loop trials, seven jitted calls of 8
  batch_size: 8
