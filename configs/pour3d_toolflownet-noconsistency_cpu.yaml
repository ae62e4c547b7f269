# PourWater-3D, a row of the paper's Table 1 under the `cpu` protocol.
# No Consistency: point matching after the SVD without the consistency term.
inherit: pour3d_toolflownet_cpu.yaml
run_dir: runs/pour3d_toolflownet-noconsistency_cpu
policy:
  consistency_weight: 0.0
