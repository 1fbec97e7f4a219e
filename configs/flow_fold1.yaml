# 4-fold validation, fold 1: every robot demo of Pick Bowl #1 is held out (evaluation only);
# the human videos of #1 and the robot demos of the other settings train. Pick Bowl only, so
# that heldout_settings does not also hold out setting 1 of other tasks.
_base_: flow_r10_h30
name: flow_fold1
data:
  tasks: [pick_bowl]
  heldout_settings: [1]
flow_train:
  workdir: runs/flow_fold1
