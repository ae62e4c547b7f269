# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Dense Transformation (PM): as above, point matching on the tool points.
inherit: pour3d_directvector_paper.yaml
run_dir: runs/pour3d_densetransformation-pm_paper
policy:
  method: densetransformation
  loss: pm
