# PourWater-3D, ToolFlowNet (PM + consistency), the `cpu` protocol (base/cpu.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/cpu.yaml
task: PourWater-3D
run_dir: runs/pour3d_toolflownet_cpu
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.5     # lambda (paper, Table 7: best for PourWater-3D)
data:
  path: data/PourWater-3D_50
