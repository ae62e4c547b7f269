# ScoopBall-6D, ToolFlowNet (PM + consistency), the `paper` protocol (base/paper.yaml).
# The other rows of Table 1 for this task and protocol inherit this file.
inherit: base/paper.yaml
task: ScoopBall-6D
run_dir: runs/scoop6d_toolflownet_paper
policy:
  method: toolflownet
  loss: pm
  consistency_weight: 0.1     # lambda (paper, Table 7: used for ScoopBall-6D)
data:
  path: data/ScoopBall-6D_25
  num_demos: 25               # the paper trains ScoopBall-6D on 25 demonstrations
