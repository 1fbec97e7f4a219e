# `sfcrp main main`: the paper-scale run on simulated data. R10+H30 demonstrations of every task,
# SFCr and FCrP at the defaults of docs/design.md, FCrP with predicted flows (PF) and point-cloud masking (MP).
_base_: gen_r10h30
name: main
main:
  workdir: runs/main
# Departure from the paper (README "Departures"): SFCr trains with a squared-error loss on offsets
# normalised by 10 cm. With the paper's L1 most queries are static and the median pulls every
# prediction to no motion (held-out in-box moving-point ADE = the no-motion ADE).
sfcr:
  loss: l2
  offset_scale: 0.1
