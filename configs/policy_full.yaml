# FCrP as in the paper: predicted flows (PF) + random point-cloud masking (MP).
# Needs predicted flows: `sfcrp predict-flows FLOW_RUN DATASET`, then fcrp.flow_id=<printed id>.
_base_: default
name: policy_full
fcrp:
  use_predicted_flow: true
  mask_point_cloud_p: 0.5
policy_train:
  workdir: runs/policy_full
