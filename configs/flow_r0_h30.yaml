# SFCr from human videos only (R0+H30); evaluated on held-out robot demos (unseen embodiment).
# max_*_episodes count per task name, and per setting for data.setting_tasks (Pick Bowl #0-#6).
_base_: flow_r10_h30
name: flow_r0_h30
data:
  max_robot_episodes: 0
  max_human_episodes: 30
flow_train:
  workdir: runs/flow_r0_h30
