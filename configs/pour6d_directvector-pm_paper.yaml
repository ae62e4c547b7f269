# PourWater-6D, a row of the paper's Table 1 under the `paper` protocol.
# PCL Direct Vector (PM): point matching on the tool points instead of the 6-vector MSE.
inherit: pour6d_directvector_paper.yaml
run_dir: runs/pour6d_directvector-pm_paper
policy:
  loss: pm
