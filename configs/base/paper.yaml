# The `paper` protocol (Seita et al. 2022, Sec. 5 and appendix): 100 demonstrations, 2000 points,
# 64 neighbours, 500 epochs of batch 24 at lr 1e-4, an evaluation every 25 epochs on 25 held-out
# seeds, 5 training seeds; a GPU job (device auto: CUDA when present, it runs on a CPU too).
protocol: paper
protocol_seeds: [0, 1, 2, 3, 4]
policy:
  max_points: 2000
  neighbors1: 64
  neighbors2: 64
  target_scale: 250.0
  precision: fp32             # the exact float32 network of the paper
data:
  num_demos: 100
  generate_seed: 0
train:
  epochs: 500
  batch_size: 24
  lr: 1.0e-4
  seed: 0
  device: auto
eval:
  every_epochs: 25
  episodes: 25
  seed_start: 100000
