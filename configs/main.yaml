# `sfcrp main main`: the paper-scale run on simulated data. R10+H30 demonstrations of every task,
# SFCr and FCrP at the defaults of docs/design.md, FCrP with predicted flows (PF) and point-cloud masking (MP).
_base_: gen_r10h30
name: main
# R10+H30 (gen_r10h30) plus 2 held-out robot demos on every setting of each task (split "test",
# never trained on): SFCr's ADE / FDE per setting, Pick Bowl #4-#6 included
sim:
  demo_jobs:
    - pick_bowl:robot:robot:10
    - pick_bowl:human:all:30
    - open_drawer:robot:robot:10t
    - open_drawer:human:all:30t
    - fold_cloth:robot:robot:10t
    - fold_cloth:human:all:30t
    - pick_bowl:robot:all:2:test
    - open_drawer:robot:all:2:test
    - fold_cloth:robot:all:2:test
data:
  heldout_robot_episodes: 0
  # grain worker processes: on an H200 host (16 cores) SFCr trained at 17 steps/s with the
  # in-process loader and 41 with 4 workers, against 93 for the step alone
  # (benchmarks/train_rates.py; benchmarks/RESULTS.md, "Main job")
  num_workers: 4
  device_frames_max_mib: 12000  # all three tasks' clouds (~2.5 GiB) stay on the device
main:
  workdir: runs/main
# Departure from the paper (README "Departures"): SFCr trains with a squared-error loss on offsets
# normalised by 10 cm. With the paper's L1 most queries are static and the median pulls every
# prediction to no motion (held-out in-box moving-point ADE = the no-motion ADE).
sfcr:
  loss: l2
  offset_scale: 0.1
# Departure (README "Departures"): actions measured from the flow's effector trajectory, so the
# policy follows a flow towards the new bowl positions #4 and #5 instead of heading for the seen
# ones. Pick Bowl at paper scale (H100, eval seed 0): #4 0/20 -> 8/20, #5 4/20 -> 16/20.
fcrp:
  action_anchor: flow
