# PourWater-6D, ToolFlowNet (PM + consistency), the `cpu` protocol (base/cpu.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/cpu.yaml
task: PourWater-6D
run_dir: runs/pour6d_toolflownet_cpu
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.1     # lambda (paper, Table 7: used for PourWater-6D)
data:
  path: data/PourWater-6D_50
