# PourWater-6D, a row of the paper's Table 1 under the `cpu` protocol.
# PM before SVD: point matching on the flow itself, no gradient through the SVD, no consistency.
inherit: pour6d_toolflownet_cpu.yaml
run_dir: runs/pour6d_toolflownet-pmbeforesvd_cpu
policy:
  loss: pm_before_svd
  consistency_weight: 0.0
