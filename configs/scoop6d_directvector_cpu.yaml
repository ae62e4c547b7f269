# ScoopBall-6D, a row of the paper's Table 1 under the `cpu` protocol.
# PCL Direct Vector (MSE): a classification PointNet++ regressing the action vector.
inherit: scoop6d_toolflownet_cpu.yaml
run_dir: runs/scoop6d_directvector_cpu
policy:
  method: directvector
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
