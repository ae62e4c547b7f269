# ScoopBall-6D: ScoopBall-4D with the full SE(3) action and a ladle with drain holes (the paper
# added them so that the water in the bowl drains instead of pushing the ball out).
inherit: scoopball_4d.yaml
task: ScoopBall-6D
action_dims: [0, 1, 2, 3, 4, 5]
scene:
  start_tilt: 0.15                 # rad, about a random horizontal axis
ladle:
  # five drain holes around the bottom: [polar angle from the bottom, azimuth, radius] (rad, rad, m).
  # Water keeps half a spacing (0.009 m) from every surface, so a hole passes water only where its
  # radius is well above that; at 0.02 m they drain the bowl while the ball (0.03 m) cannot pass.
  holes:
    - [0.6, 0.0, 0.02]
    - [0.6, 1.2566371, 0.02]
    - [0.6, 2.5132741, 0.02]
    - [0.6, 3.7699112, 0.02]
    - [0.6, 5.0265482, 0.02]
demonstrator:
  tilt: 0.35                       # rad: the leading rim dips toward the ball while scooping
  track_lift: true                 # the bowl stays under the ball while its rim is in the water
