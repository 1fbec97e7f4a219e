# Ablation "w/o PC": no point-cloud input at all; flow + proprio only (masking is moot).
_base_: policy_full
name: policy_wo_pc
fcrp:
  use_point_cloud: false
  mask_point_cloud_p: 0.0
policy_train:
  workdir: runs/policy_wo_pc
