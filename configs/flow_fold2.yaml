# 4-fold validation, fold 2: every robot demo of Pick Bowl #2 is held out (evaluation only);
# the human videos of #2 and the robot demos of the other settings train. Pick Bowl only, so
# that heldout_settings does not also hold out setting 2 of other tasks.
_base_: flow_r10_h30
name: flow_fold2
data:
  tasks: [pick_bowl]
  heldout_settings: [2]
flow_train:
  workdir: runs/flow_fold2
