# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Direct Vector (MSE): a classification PointNet++ regressing the action vector.
inherit: pour3d_toolflownet_paper.yaml
run_dir: runs/pour3d_directvector_paper
policy:
  method: directvector
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
