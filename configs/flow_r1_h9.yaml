# SFCr data setting R1+H9: 1 robot demo + 9 human videos per task.
# max_*_episodes count per task name, and per setting for data.setting_tasks (Pick Bowl #0-#6).
_base_: flow_r10_h30
name: flow_r1_h9
data:
  max_robot_episodes: 1
  max_human_episodes: 9
flow_train:
  workdir: runs/flow_r1_h9
