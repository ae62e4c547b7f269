# PourWater-3D, directvector, sized for a 2-vCPU machine: demos + training + evaluation of one run
# within about 60 minutes (docs/results/README.md has the measured wall times and CPUs).
# Fewer demos, points, neighbours, epochs and evaluation episodes than the paper
# (configs/pour3d_directvector_paper.yaml).
task: PourWater-3D
protocol: cpu
protocol_seeds: [0]
run_dir: runs/pour3d_directvector_cpu
policy:
  method: directvector
  max_points: 512
  neighbors1: 16
  neighbors2: 16
  loss: mse
  consistency_weight: 0.0     # unused by Direct Vector
  target_scale: 250.0
  precision: auto            # bf16 where the CPU has it natively (AVX512-BF16 / AMX), else fp32
data:
  path: data/PourWater-3D_50
  num_demos: 50
  generate_seed: 0
train:
  epochs: 20
  batch_size: 24
  lr: 1.0e-4
  seed: 0
eval:
  every_epochs: 5
  episodes: 10
  seed_start: 100000
