# ScoopBall-6D, a row of the paper's Table 1 under the `paper` protocol.
# No Skip Conn.: the segmentation PointNet++ without its skip connections.
inherit: scoop6d_toolflownet_paper.yaml
run_dir: runs/scoop6d_toolflownet-noskip_paper
policy:
  skip_connections: false
