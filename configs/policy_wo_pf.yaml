# Ablation "w/o PF": trained on ground-truth flow (in-box tracks), with MP.
_base_: policy_full
name: policy_wo_pf
fcrp:
  use_predicted_flow: false
policy_train:
  workdir: runs/policy_wo_pf
