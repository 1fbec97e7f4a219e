# `sfcrp main reproduce_pick_bowl`: Table II's Pick Bowl columns (#0-#6) alone, the paper's
# generalisation claim: R10 on #0-#3 and H30 on every setting, so #4-#6 are learnt from human
# video only, where DP3 (robot demos only) should fail. `reproduce` with Pick Bowl's demo jobs.
_base_: reproduce
name: reproduce_pick_bowl
main:
  workdir: runs/reproduce_pick_bowl
  per_task: false  # one task: the run is not nested in RUN_DIR/pick_bowl/
sim:
  demo_jobs:
    - pick_bowl:robot:robot:10
    - pick_bowl:human:all:30
    - pick_bowl:robot:all:2:test  # held out: SFCr's ADE / FDE on every setting, #4-#6 included
