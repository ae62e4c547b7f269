# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# No Skip Conn.: the segmentation PointNet++ without its skip connections.
inherit: pour3d_toolflownet_paper.yaml
run_dir: runs/pour3d_toolflownet-noskip_paper
policy:
  skip_connections: false
