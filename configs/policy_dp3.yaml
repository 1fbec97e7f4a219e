# DP3 baseline: full-scene cloud in the world frame (512 points), no flow, DP3's own settings
# (horizon 16, 2 observation steps (s_t-1, s_t), actions from t-1, 8 executed, UNet dims
# 512-1024-2048, no execution mask).
_base_: default
name: policy_dp3
fcrp:
  local_frame: false
  use_flow: false
  use_predicted_flow: false
  mask_point_cloud_p: 0.0
  n_obs_states: 2
  use_exec_mask: false
  fixed_offset: 1
  horizon: 16
  n_action: 8
  down_dims: [512, 1024, 2048]
  crop_method: fps
policy_train:
  workdir: runs/policy_dp3
