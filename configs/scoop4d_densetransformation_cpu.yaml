# ScoopBall-4D, a row of the paper's Table 1 under the `cpu` protocol.
# PCL Dense Transformation (MSE): the segmentation PointNet++'s 6-vector on a point at the pivot.
inherit: scoop4d_directvector_cpu.yaml
run_dir: runs/scoop4d_densetransformation_cpu
policy:
  method: densetransformation
