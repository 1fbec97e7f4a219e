# SFCr trained on robot demos only (R10+H0).
_base_: flow_r10_h30
name: flow_r10_h0
data:
  embodiments: [robot]
  max_human_episodes: 0
flow_train:
  workdir: runs/flow_r10_h0
