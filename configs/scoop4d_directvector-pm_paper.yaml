# ScoopBall-4D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Direct Vector (PM): point matching on the tool points instead of the 6-vector MSE.
inherit: scoop4d_directvector_paper.yaml
run_dir: runs/scoop4d_directvector-pm_paper
policy:
  loss: pm
