# SFCr on the paper's full data setting R10+H30, i.e. every episode of a store generated with
# the gen_r10h30 preset (10 robot demos + 30 human videos per task; per Pick Bowl setting).
# Robot episodes held out for ADE/FDE (split != train, else the last
# data.heldout_robot_episodes per task, see data/selection.py) never train.
_base_: default
name: flow_r10_h30
data:
  max_robot_episodes: -1
  max_human_episodes: -1
flow_train:
  workdir: runs/flow_r10_h30
