# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# PM before SVD: point matching on the flow itself, no gradient through the SVD, no consistency.
inherit: pour3d_toolflownet_paper.yaml
run_dir: runs/pour3d_toolflownet-pmbeforesvd_paper
policy:
  loss: pm_before_svd
  consistency_weight: 0.0
