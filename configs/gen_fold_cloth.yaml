# Fold Cloth part of R10+H30: 10 robot demos spread over the robot settings #0-#1,
# 30 human videos spread over all settings #0-#3.
# Run: sfcrp gen-demos OUT --preset gen_fold_cloth
_base_: default
name: gen_fold_cloth
sim:
  demo_jobs:
    - fold_cloth:robot:robot:10t
    - fold_cloth:human:all:30t
