# PourWater-3D, directvector, the paper's protocol (a GPU job): 100 demos, 2000 points, 64 neighbours,
# 500 epochs, evaluation every 25 epochs on 25 held-out seeds; 5 training seeds (protocol_seeds;
# run them all with --all-seeds). See docs of tfn.config for every key.
task: PourWater-3D
protocol: paper
protocol_seeds: [0, 1, 2, 3, 4]
run_dir: runs/pour3d_directvector_paper
policy:
  method: directvector
  max_points: 2000
  neighbors1: 64
  neighbors2: 64
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
  target_scale: 250.0
  precision: fp32             # the exact float32 network of the paper
data:
  path: data/PourWater-3D_100
  num_demos: 100
  generate_seed: 0
train:
  epochs: 500
  batch_size: 24
  lr: 1.0e-4
  seed: 0
  device: auto               # CUDA when present: the paper protocol is a GPU job; it runs on a CPU too
eval:
  every_epochs: 25
  episodes: 25
  seed_start: 100000
