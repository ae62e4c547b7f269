# PourWater-3D, ToolFlowNet (PM + consistency), the `paper` protocol (base/paper.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/paper.yaml
task: PourWater-3D
run_dir: runs/pour3d_toolflownet_paper
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.5     # lambda (paper, Table 7: best for PourWater-3D)
data:
  path: data/PourWater-3D_100
