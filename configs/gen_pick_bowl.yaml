# Pick Bowl part of R10+H30: 10 robot demos on each seen setting #0-#3, 30 human videos on #0-#6.
_base_: default
name: gen_pick_bowl
sim:
  demo_jobs:
    - pick_bowl:robot:robot:10
    - pick_bowl:human:all:30
