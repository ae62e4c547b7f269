# PourWater-6D, ToolFlowNet (PM + consistency), the `paper` protocol (base/paper.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/paper.yaml
task: PourWater-6D
run_dir: runs/pour6d_toolflownet_paper
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.1     # lambda (paper, Table 7: used for PourWater-6D)
data:
  path: data/PourWater-6D_100
