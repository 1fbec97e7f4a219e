# `sfcrp main reproduce`: the paper's Table II / III and Figure 3 in one command. The main job
# (R10+H30 of every task, one SFCr) trains and evaluates Ours, the DP3 baseline and the
# ablations w/o PF&MP and w/o PC on the same demonstrations and flow model, 20 closed-loop trials
# per setting, and writes RUN_DIR/report.md and RUN_DIR/table2_<card>.json (sfcrp_jax.report).
_base_: main
name: reproduce
main:
  workdir: runs/reproduce
  methods: [ours, dp3, wo_pf_mp, wo_pc]
eval:
  trials: 20
