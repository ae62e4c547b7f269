# ScoopBall-6D, a row of the paper's Table 1 under the `cpu` protocol.
# MSE after SVD: MSE of the SVD's action instead of point matching, with consistency.
inherit: scoop6d_toolflownet_cpu.yaml
run_dir: runs/scoop6d_toolflownet-mseaftersvd_cpu
policy:
  loss: mse
