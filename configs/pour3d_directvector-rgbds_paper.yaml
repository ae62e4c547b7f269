# PourWater-3D, a row of the paper's Table 1 under the `paper` protocol.
# RGBD+S Direct Vector: Direct Vector with a CNN on the RGB and depth images and one binary mask per
# class (tfn.policies.image_direct_vector), MSE; 100x100 images and batch 128 as the paper's appendix.
inherit: pour3d_directvector_paper.yaml
run_dir: runs/pour3d_directvector-rgbds_paper
policy:
  input: rgbd
  image_masks: true
  image_size: 100             # the task camera's 128x128 images resized to the paper's 100x100
data:
  path: data/PourWater-3D_100_images
  task_overrides:
    observation:
      images: true
train:
  batch_size: 128             # the paper's CNN batch (PointNet++: 24)
