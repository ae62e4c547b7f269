# The `cpu` protocol: the paper's recipe (base/paper.yaml) cut to fit a 2-vCPU machine without
# bf16 instructions (docs/deviations.md lists the cuts). Every <task>_<method>_cpu.yaml inherits
# this through its task's ToolFlowNet config; docs/results/README.md has the measured wall times.
protocol: cpu
protocol_seeds: [0, 1, 2]     # training seeds (tfn.experiment --seeds, tfn.train --all-seeds)
policy:
  max_points: 512             # paper: 2000
  neighbors1: 16              # paper: 64
  neighbors2: 16
  target_scale: 250.0         # flows/actions learnt in metres * 250 (paper, appendix "Scaling Targets")
  precision: auto             # bf16 where the CPU has it natively (AVX512-BF16 / AMX), else fp32
data:
  num_demos: 50               # paper: 100
  generate_seed: 0
train:
  epochs: 20                  # paper: 500
  batch_size: 24
  lr: 1.0e-4
  seed: 0
  device: cpu
eval:
  every_epochs: 5             # paper: 25
  episodes: 25                # held-out seeds seed_start .. seed_start + 24, as the paper
  seed_start: 100000
  background: true            # evaluate beside the training, on the second core (tfn.background)
