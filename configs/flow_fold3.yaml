# 4-fold validation, fold 3: every robot demo of Pick Bowl #3 is held out (evaluation only);
# the human videos of #3 and the robot demos of the other settings train. Pick Bowl only, so
# that heldout_settings does not also hold out setting 3 of other tasks.
_base_: flow_r10_h30
name: flow_fold3
data:
  tasks: [pick_bowl]
  heldout_settings: [3]
flow_train:
  workdir: runs/flow_fold3
