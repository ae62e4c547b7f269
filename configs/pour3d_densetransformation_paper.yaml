# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Dense Transformation (MSE): the segmentation PointNet++'s 6-vector on a point at the pivot.
inherit: pour3d_directvector_paper.yaml
run_dir: runs/pour3d_densetransformation_paper
policy:
  method: densetransformation
