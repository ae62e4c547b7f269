# PourWater-6D: PourWater-3D with the full SE(3) action and a random start pose.
inherit: pourwater_3d.yaml
task: PourWater-6D
action_dims: [0, 1, 2, 3, 4, 5]
scene:
  start_pose:                      # tasks.md: lifted, shifted in z, tilted about x and y
    lift: [0.05, 0.15]             # m above the lowest floor-clear height
    shift_z: [-0.2, 0.2]           # m
    tilt_x: [-0.39269908, 0.39269908]   # rad (pi/8)
    tilt_y: [-0.78539816, 0.78539816]   # rad (pi/4)
