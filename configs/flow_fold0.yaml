# 4-fold validation, fold 0: every robot demo of Pick Bowl #0 is held out (evaluation only);
# the human videos of #0 and the robot demos of the other settings train. Pick Bowl only, so
# that heldout_settings does not also hold out setting 0 of other tasks.
_base_: flow_r10_h30
name: flow_fold0
data:
  tasks: [pick_bowl]
  heldout_settings: [0]
flow_train:
  workdir: runs/flow_fold0
