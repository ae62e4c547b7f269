# ScoopBall-6D, a row of the paper's Table 1 under the `cpu` protocol.
# PCL Direct Vector (PM): point matching on the tool points instead of the 6-vector MSE.
inherit: scoop6d_directvector_cpu.yaml
run_dir: runs/scoop6d_directvector-pm_cpu
policy:
  loss: pm
