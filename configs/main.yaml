# `sfcrp main main`: the paper-scale run on simulated data. R10+H30 demonstrations of every task,
# SFCr and FCrP at the defaults of docs/design.md, FCrP with predicted flows (PF) and point-cloud masking (MP).
_base_: gen_r10h30
name: main
main:
  workdir: runs/main
