# ScoopBall-6D, a row of the paper's Table 1 under the `cpu` protocol.
# PCL Dense Transformation (PM): as above, point matching on the tool points.
inherit: scoop6d_directvector_cpu.yaml
run_dir: runs/scoop6d_densetransformation-pm_cpu
policy:
  method: densetransformation
  loss: pm
