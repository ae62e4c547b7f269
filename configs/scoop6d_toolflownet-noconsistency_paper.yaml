# ScoopBall-6D, a row of the paper's Table 1 under the `paper` protocol.
# No Consistency: point matching after the SVD without the consistency term.
inherit: scoop6d_toolflownet_paper.yaml
run_dir: runs/scoop6d_toolflownet-noconsistency_paper
policy:
  consistency_weight: 0.0
