# PourWater-3D, a row of the paper's Table 1 under the `cpu` protocol.
# D Direct Vector: Direct Vector with a CNN on the depth image (tfn.policies.image_direct_vector),
# MSE on the action vector. The other image rows (-ds, -rgb, -rgbs, -rgbd, -rgbds) inherit this file.
inherit: pour3d_directvector_cpu.yaml
run_dir: runs/pour3d_directvector-d_cpu
policy:
  input: depth                # depth, rgb or rgbd images (cloud: PCL Direct Vector)
  image_masks: false          # true: one binary segmentation mask per class as extra channels (+S)
  image_size: 64              # the task camera's 128x128 images averaged to 64x64 (paper: 100x100)
data:
  path: data/PourWater-3D_50_images   # the same demonstrations with camera images, shared by the image rows
  task_overrides:
    observation:
      images: true            # the dataset records, and the evaluation env observes, rgb/depth/seg
