# ScoopBall-4D, a row of the paper's Table 1 under the `cpu` protocol.
# No Skip Conn.: the segmentation PointNet++ without its skip connections.
inherit: scoop4d_toolflownet_cpu.yaml
run_dir: runs/scoop4d_toolflownet-noskip_cpu
policy:
  skip_connections: false
