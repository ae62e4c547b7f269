# PourWater-3D: pour the water of the controlled cup into the target cup in +x.
# Units: metres, radians, steps. World frame y-up, floor y = 0. Numbers from
# ../shared/design/tasks.md (SoftGym's PourWater generator, shrunk to ~75% of its largest cup).
task: PourWater-3D
env_class: tasks.pour:PourWater
class_names: [controlled_cup, target_cup, water]

# The action: per inner step, the controlled cup's SE(3) delta about its pivot (centre of its
# floor), world frame, [dx, dy, dz, rx, ry, rz]. 3D uses dx, dy and the tilt about z.
action_dims: [0, 1, 5]
max_translation: 0.01        # m per inner step, each translation component
max_rotation: 0.015          # rad per inner step, each rotation component
action_repeat: 8             # inner steps (0.01 s each) per env step
horizon: 100                 # env steps, no early termination
pivot_bounds:                # the pivot is clipped into this box (inside the simulated world)
  lo: [-0.45, 0.0, -0.45]
  hi: [1.25, 1.45, 0.45]

collision: whole             # a move into an obstacle: `whole` executes its largest legal fraction;
                             # `slide` then each remaining component alone, as far as it is legal

success_fraction: 0.75       # success: at least this fraction of the water inside the target

sim:                         # fluidsim.SimConfig fields
  friction_rate: 44.6        # 1/s, water against the tools (cups, box, ladle): the demonstrator
                             # is tuned with it; free slip (the simulator's default, 0) pours
                             # faster and spills ~10 points more (docs/deviations.md)
  max_particles: 5000
  domain_lo: [-0.6, 0.0, -0.6]
  domain_hi: [1.4, 1.6, 0.6]

scene:
  footprint_particles: [4, 10]     # n_x, n_z: water footprint in particle spacings (inclusive)
  column_factors: [3.5, 4.0]       # n_y = round(f * min(n_x, n_z)), f drawn from these (SoftGym)
  controlled_margin: 0.1           # controlled cup inner width = n * spacing + this (m)
  target_margin: 0.07              # target cup inner width = n * spacing + this (m)
  fill_fraction: [0.5, 0.6]        # settled water height / controlled cavity height
  target_extra_height: [0.0, 0.1]  # target cup height = controlled cup height + U(this) (m)
  wall: [0.02, 0.03]               # wall thickness of both cups (m)
  gap: [0.08, 0.25]                # distance between the cups' facing outer walls (m)
  settle_steps: 60                 # inner steps run at reset so the water is at rest
  settle_attempts: 3               # resample the scene this many times if water escapes
  start_pose: null                 # 6D: random start pose of the controlled cup (see 6D config)

observation:
  camera:                          # front-high view: keeps a lifted, tilted cup in frame
    # SoftGym's view (position [1.2, 1.5, 0.1], yaw 0.45 pi, pitch -65 deg) loses the controlled
    # cup once the demonstrator lifts it over a tall target (no tool point in 7.5% of the steps
    # of 50 demonstrations, 18 of them affected); a policy that stops seeing the tool cannot
    # recover. This view has the whole cup in frame in 99% of those steps and part of it in all.
    position: [0.35, 1.8, 2.1]
    look_at: [0.35, 0.6, 0.0]
    fov_y_deg: 45.0
    width: 128
    height: 128
  video_camera:                    # videos: a front view of both cups, the stream and the spill
    position: [0.3, 1.1, 2.05]
    look_at: [0.3, 0.58, 0.0]
    fov_y_deg: 45.0
    width: 640                     # pixels of the frames env.render() returns (even numbers)
    height: 480
    style: liquid                  # "liquid": smooth water, glass cups; "solid": the observation look
  max_points: 2000
  water: particles                 # "particles" (ground truth, the paper) or "camera" (depth pixels)
  tool_mode: observed              # "observed" (camera), "keypoints" or "full" (see fluidsim.pointcloud)
  allow_empty_tool: true           # a frame where the camera misses the cup: info["tool_visible"] False
  images: false                    # add rgb/depth/seg to the observation

demonstrator:
  max_speed: 0.008                 # m per inner step while carrying water (0.8 m/s)
  accel: 0.0015                    # change of commanded speed per env step (m per inner step)
  clearance: 0.03                  # controlled cup floor above the target rim (m)
  tilt_about: lip                  # the pour tilts about the lip, or the "pivot" (SoftGym's expert)
  lip_offset_fraction: 0.1         # lip over the target cavity at this fraction of its width
  tilt_rate: 0.008727              # rad per inner step while pouring (0.5 degree)
  fast_tilt_rate: 0.012            # rad per inner step until the water nears the lip
  slow_tilt_margin: 0.2            # rad before the tilt at which still water reaches the lip
  tilt_back_rate: 0.014            # rad per inner step back to upright
  max_tilt: 2.618                  # rad (150 degrees: a thin film clings to a wall tilted less)
  hold_steps: 12                   # at most this many env steps at full tilt ...
  empty_fraction: 0.01             # ... or until at most this fraction of the water is left
  untilt_rate: 0.012               # rad per inner step (6D: undo the start tilt)
  nudge_up: 0.005                  # lip raised this much after a blocked step (m)
  position_tolerance: 0.003        # m: pre-pour pose reached
