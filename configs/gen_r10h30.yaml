# The paper's demonstration set (R10+H30): per task 10 robot demonstrations and 30 human videos.
# Each Pick Bowl setting counts as a task (paper, Sec. V): 10 robot demos on each seen setting
# #0-#3, 30 human videos on each of #0-#6 (#4-#6 have human videos only). Open Drawer and Fold
# Cloth: 10 robot demos spread over their robot settings, 30 human videos over all settings.
# Run: sfcrp gen-demos --preset gen_r10h30 OUT
_base_: default
name: gen_r10h30
sim:
  demo_jobs:
    - pick_bowl:robot:robot:10
    - pick_bowl:human:all:30
    - open_drawer:robot:robot:10t
    - open_drawer:human:all:30t
    - fold_cloth:robot:robot:10t
    - fold_cloth:human:all:30t
