# ScoopBall-4D, ToolFlowNet (PM + consistency), the `paper` protocol (base/paper.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/paper.yaml
task: ScoopBall-4D
run_dir: runs/scoop4d_toolflownet_paper
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.1     # lambda (paper, Table 7: used for ScoopBall-4D)
data:
  path: data/ScoopBall-4D_100
