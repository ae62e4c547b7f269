# ScoopBall-4D: scoop the floating ball out of a box of water with a ladle (solid bowl).
# Units: metres, radians, steps. World frame y-up, floor y = 0. Numbers from
# ../shared/design/tasks.md (SoftGym's ScoopBall: a 0.254 m square box of ~4000 particles).
task: ScoopBall-4D
env_class: tasks.scoop:ScoopBall
class_names: [ladle, ball]

# The action: per inner step, the ladle's SE(3) delta about its pivot (the top of its handle),
# world frame, [dx, dy, dz, rx, ry, rz]. 4D uses dx, dy, dz and ry: the rotation about the
# vertical axis through the pivot (the handle is vertical, so it turns the ladle about its handle).
action_dims: [0, 1, 2, 4]
max_translation: 0.004       # m per inner step, each translation component
max_rotation: 0.022          # rad per inner step, each rotation component
action_repeat: 8             # inner steps (0.01 s each) per env step
horizon: 100                 # env steps, no early termination
pivot_bounds:                # the pivot is clipped into this box (inside the simulated world)
  lo: [-0.35, 0.05, -0.35]
  hi: [0.35, 0.95, 0.35]

collision: whole             # a move into an obstacle: `whole` executes its largest legal fraction;
                             # `slide` then each remaining component alone, as far as it is legal

success_height: 0.1          # success: the ball's centre this far above the rest water surface ...
success_steps: 10            # ... and inside the box's footprint for this many consecutive env steps

sim:                         # fluidsim.SimConfig fields
  friction_rate: 44.6        # 1/s, water against the box and the ladle: the demonstrators are
                             # tuned with it, as PourWater's (the simulator's default is free
                             # slip, 0; docs/deviations.md)
  max_particles: 4200
  domain_lo: [-0.4, 0.0, -0.4]
  domain_hi: [0.4, 1.0, 0.4]

scene:
  box_inner: 0.254                 # inner side of the square water box (m)
  box_wall: 0.02                   # its wall and floor thickness (m)
  freeboard: 0.09                  # box wall height above the rest water surface (m)
  water_layers: 20                 # lattice layers of water at the rest spacing (14 x 14 per layer)
  ball_radius: 0.03                # m
  ball_density_ratio: 0.5          # ball density / water density (floats half submerged)
  ball_region: 0.075               # the ball's rest centre: |x|, |z| <= this (m, box centre at 0) ...
  ball_clearance: 0.012            # ... with a legal bowl position whose rim clears the ball by this (m)
  start_height: [0.03, 0.07]       # bowl bottom above the rest water surface at the start (m)
  start_offset: 0.03               # bowl centre |x|, |z| <= this at the start (m)
  start_yaw: [-3.14159265, 3.14159265]   # rad about the vertical through the pivot
  start_tilt: 0.0                  # rad: tilt of the start pose about a random horizontal axis (6D)
  settle_steps: 40                 # inner steps run at reset so water and ball are at rest

ladle:                             # tasks.ladle.LadleSpec: the procedural ladle mesh
  bowl_radius: 0.076               # outer radius of the spherical bowl (m)
  thickness: 0.006                 # bowl wall (m)
  rim_angle: 1.5707963             # polar angle of the rim from the bottom (rad): a hemisphere
  handle_length: 0.204             # rim to pivot (m): 0.28 m from the pivot to the bowl's bottom
  handle_width: 0.014              # the handle's width along the rim (m); its depth is the wall
  handle_tilt: 0.0                 # the handle's tilt outward from vertical (rad)
  segments: 64                     # azimuth cells of the bowl mesh
  rings: 24                        # polar cells of the bowl mesh
  holes: []                        # drain holes: [polar angle, azimuth, radius] each (rad, rad, m)
  voxel_size: 0.0035               # MeshSDF voxel (m)
  padding: 0.02                    # MeshSDF grid margin around the mesh (m)

observation:
  camera:                          # top-down over the box (image top toward -z)
    position: [0.0, 1.2, 0.0]
    look_at: [0.0, 0.3, 0.0]
    up: [0.0, 0.0, -1.0]
    fov_y_deg: 45.0
    width: 128
    height: 128
  video_camera:                    # videos: an oblique front view of the water, the ball and the ladle
    position: [0.0, 1.0, 0.66]
    look_at: [0.0, 0.37, 0.0]
    fov_y_deg: 45.0
    width: 640                     # pixels of the frames env.render() returns (even numbers)
    height: 480
    style: liquid                  # "liquid": smooth water, glass box and ladle; "solid": the observation look
  max_points: 2000
  water: camera                    # the water is not a class of the cloud
  water_occludes: false            # the water hides nothing from the cloud's camera (the paper)
  tool_mode: observed              # "observed" (camera), "keypoints" or "full" (unoccluded model)
  allow_empty_tool: true
  images: false

demonstrator:
  depth: 0.05                      # bowl rim this far below the rest water surface while scooping (m)
  speed: 0.003                     # m per inner step of the bowl's centre in the water
  lower_speed: 0.004               # m per inner step while lowering
  lift_speed: 0.003                # m per inner step while lifting the ball ...
  slow_lift_speed: 0.0012          # ... and until the rim is this high above the rest surface (m)
  slow_lift_until: 0.03
  dwell_steps: 2                   # env steps under the ball before lifting
  track_lift: false                # keep the bowl under the ball while the rim is in the water
  turn_rate: 0.02                  # rad per inner step
  lift_height: 0.2                 # bowl rim lifted to this height above the rest surface (m)
  position_tolerance: 0.004        # m
  under_tolerance: 0.012           # bowl centre within this of the ball (horizontal, m): lift
  tilt: 0.0                        # 6D: the bowl's tilt toward the ball while scooping (rad)
