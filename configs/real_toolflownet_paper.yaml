# ToolFlowNet on recorded real demonstrations: the paper's physical protocol (translation only;
# actions composed until the pivot has moved >= 1 cm). There is no simulator to evaluate in, so
# the run trains for `epochs` and keeps the last weights as best.pt. Convert recordings first
# (docs/real.md), one episode each:
#   python -m tfn.real convert RECORDING data/real --action-dims 0 1 2
# then: python -m tfn.train --config configs/real_toolflownet_paper.yaml task=<the recording's task>
task: Real-Scoop                 # the `task` of the recordings
protocol: paper
run_dir: runs/real_toolflownet
policy:
  method: toolflownet
  max_points: 2000
data:
  path: data/real
  num_demos: 25                  # converted recordings in data/real
  generator: recorded            # never generated: a missing dataset is an error that says how to make it
train:
  device: auto                   # CUDA when present
  epochs: 500
  batch_size: 24
eval:
  episodes: 0                    # no closed-loop evaluation
  normalize: false
