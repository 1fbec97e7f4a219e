# Open Drawer part of R10+H30: 10 robot demos spread over the robot settings #0-#2,
# 30 human videos spread over all settings #0-#4.
# Run: sfcrp gen-demos OUT --preset gen_open_drawer
_base_: default
name: gen_open_drawer
sim:
  demo_jobs:
    - open_drawer:robot:robot:10t
    - open_drawer:human:all:30t
