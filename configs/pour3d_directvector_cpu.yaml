# PourWater-3D, a row of the paper's Table 1 under the `cpu` protocol.
# PCL Direct Vector (MSE): a classification PointNet++ regressing the action vector.
inherit: pour3d_toolflownet_cpu.yaml
run_dir: runs/pour3d_directvector_cpu
policy:
  method: directvector
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
