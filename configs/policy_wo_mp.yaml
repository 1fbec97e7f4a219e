# Ablation "w/o MP": predicted flows, the cropped clouds are never masked.
_base_: policy_full
name: policy_wo_mp
fcrp:
  mask_point_cloud_p: 0.0
policy_train:
  workdir: runs/policy_wo_mp
