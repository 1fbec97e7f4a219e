# Smoke test of gen-demos: one robot and one human Pick Bowl demo, small batches and clouds.
_base_: default
name: gen_tiny
data:
  n_points: 1024
sim:
  batch_size: 2
  n_tracks: 128
  demo_jobs:
    - pick_bowl:robot:0:1
    - pick_bowl:human:6:1
