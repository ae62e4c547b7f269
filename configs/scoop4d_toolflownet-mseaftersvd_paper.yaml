# ScoopBall-4D, a row of the paper's Table 1 under the `paper` protocol.
# MSE after SVD: MSE of the SVD's action instead of point matching, with consistency.
inherit: scoop4d_toolflownet_paper.yaml
run_dir: runs/scoop4d_toolflownet-mseaftersvd_paper
policy:
  loss: mse
