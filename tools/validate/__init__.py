"""Physics checked against experiments: `python -m tools.validate [--json] [--plots DIR]`.

Each case builds a scene as a new user would (fluidsim.World, the world box as the tank; world
frame y-up, metres, seconds, floor y = 0), runs it and compares it with a reference:

- `dambreak`: a square column collapsing (slab and 3D), front and wall height against Martin and
  Moyce (1952) and Koshizuka and Oka (1996); the resolution study at three spacings;
- `tank`: hydrostatics (density with depth, time to come to rest) and conservation (particle
  count, centre-of-mass drift at rest, sloshing period and energy decay);
- `archimedes`: submerged fraction of a floating ball over density ratios 0.2-0.9, two radii.

The reference data and their sources are in `reference`; results and plots in docs/validation/.
"""
