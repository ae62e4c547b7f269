# ScoopBall-4D, a row of the paper's Table 1 under the `cpu` protocol.
# MSE after SVD: MSE of the SVD's action instead of point matching, with consistency.
inherit: scoop4d_toolflownet_cpu.yaml
run_dir: runs/scoop4d_toolflownet-mseaftersvd_cpu
policy:
  loss: mse
