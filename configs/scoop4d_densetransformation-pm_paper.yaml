# ScoopBall-4D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Dense Transformation (PM): as above, point matching on the tool points.
inherit: scoop4d_directvector_paper.yaml
run_dir: runs/scoop4d_densetransformation-pm_paper
policy:
  method: densetransformation
  loss: pm
