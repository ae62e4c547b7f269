task: PourWater-3D
protocol: cpu
protocol_seeds:
- 0
- 1
- 2
run_dir: /work/runs/cpu/pour3d_densetransformation_cpu/seed_2
policy:
  method: densetransformation
  max_points: 512
  neighbors1: 16
  neighbors2: 16
  radius1: 0.2
  radius2: 0.4
  ratio1: 0.5
  ratio2: 0.25
  neighbor_selection: nearest
  skip_connections: true
  dropout: 0.5
  target_scale: 250.0
  loss: mse
  consistency_weight: 0.0
  min_tool_points: 3
  precision: auto
  input: cloud
  image_masks: false
  image_size: 128
data:
  path: data/PourWater-3D_50
  num_demos: 50
  generate_seed: 0
  generator: tasks
  task_overrides: {}
train:
  epochs: 20
  batch_size: 24
  lr: 0.0001
  lr_schedule: constant
  warmup_steps: 0
  seed: 2
  cache_plans: true
  resample_points: false
  action_labels: executed
  compile: false
  threads: 0
  device: cpu
  progress: true
eval:
  every_epochs: 5
  episodes: 25
  seed_start: 100000
  env_factory: tasks
  normalize: true
  max_steps: 0
  background: true
