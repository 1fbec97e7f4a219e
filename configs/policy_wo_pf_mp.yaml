# Ablation "w/o PF&MP": ground-truth flow, no point-cloud masking (the vanilla FCrP).
_base_: policy_full
name: policy_wo_pf_mp
fcrp:
  use_predicted_flow: false
  mask_point_cloud_p: 0.0
policy_train:
  workdir: runs/policy_wo_pf_mp
