# Ablation w/o SG without robot data (R0+H30): the paper's RQ1 comparison.
_base_: flow_r0_h30
name: flow_r0_h30_wo_sg
sfcr:
  seg_recolour: false
  group_drop_p: 0.0
flow_train:
  workdir: runs/flow_r0_h30_wo_sg
