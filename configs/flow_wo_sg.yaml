# Ablation w/o SG on R10+H30: no robot/hand recolouring or flag channel, no group-token drop.
_base_: flow_r10_h30
name: flow_wo_sg
sfcr:
  seg_recolour: false
  group_drop_p: 0.0
flow_train:
  workdir: runs/flow_wo_sg
