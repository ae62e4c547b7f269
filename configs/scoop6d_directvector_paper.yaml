# ScoopBall-6D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Direct Vector (MSE): a classification PointNet++ regressing the action vector.
inherit: scoop6d_toolflownet_paper.yaml
run_dir: runs/scoop6d_directvector_paper
policy:
  method: directvector
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
