# `sfcrp main reproduce`: the paper's Table II / III and Figure 3 in one command. The main job
# runs once per task (main.per_task: R10+H30 of the task, its own SFCr and policies, in
# RUN_DIR/<task>/), trains and evaluates Ours, the DP3 baseline and the ablations w/o PF&MP and
# w/o PC on each task's demonstrations and flow model, 20 closed-loop trials per setting, and
# merges the tasks into RUN_DIR/report.md and RUN_DIR/table2_<card>.json (sfcrp_jax.report).
# One model per task, not one of all three: at paper scale the three-task SFCr is 2x off on the
# gripper's in-box motion and Fold Cloth seen fell to 23/40, against 34/40 per task
# (benchmarks/RESULTS.md, "Table II, one model per task"). main.per_task=false: one SFCr.
_base_: main
name: reproduce
main:
  workdir: runs/reproduce
  methods: [ours, dp3, wo_pf_mp, wo_pc]
  per_task: true
eval:
  trials: 20
