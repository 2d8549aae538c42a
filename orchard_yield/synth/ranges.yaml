# Training ranges of `orchard-yield synth OUT --random` (docs/synth.md). Every scene draws each
# value uniformly from its [lo, hi] interval, or a category by its weight; ranges_shifted.yaml holds
# the held-out test ranges (disjoint intervals, see docs/synth.md). Lengths in metres, angles in
# degrees, colours RGB 0..1 (before lighting), reflectances 0..1.
name: train
scene:
  tile_length: [4.0, 8.0]        # m of row per tile; trees = round(length / spacing), 1..12
  row_spacing: [2.5, 4.2]
  forms:                         # tree training systems; spacing and height per form
    spindle:   {weight: 3.0, tree_spacing: [0.6, 1.4], height: [2.6, 3.6]}
    wall:      {weight: 2.0, tree_spacing: [0.5, 1.0], height: [2.3, 3.2], thickness: [0.35, 0.7]}
    v_trellis: {weight: 1.5, tree_spacing: [0.5, 1.1], height: [2.4, 3.4], v_angle: [12.0, 24.0]}
    vase:      {weight: 1.5, tree_spacing: [1.8, 2.5], height: [2.2, 3.2], scaffold_angle: [35.0, 55.0]}
  ages:                          # scales on the form's height, trunk diameter (m), leaves and fruit load
    young:  {weight: 1.0, height_scale: [0.5, 0.75], trunk_diameter: [0.015, 0.035], leaf_density: [0.35, 0.7], fruit_load: [0.0, 0.3], gnarl: [0.0, 0.02]}
    mature: {weight: 3.0, height_scale: [0.85, 1.05], trunk_diameter: [0.04, 0.09], leaf_density: [0.7, 1.3], fruit_load: [0.3, 1.0], gnarl: [0.01, 0.04]}
    old:    {weight: 1.0, height_scale: [0.95, 1.15], trunk_diameter: [0.10, 0.18], leaf_density: [0.8, 1.5], fruit_load: [0.4, 1.0], gnarl: [0.03, 0.08]}
  seasons:                       # leaf colour and density; grass colour
    early_summer: {weight: 1.0, leaf_rgb: [[0.22, 0.32], [0.50, 0.62], [0.10, 0.20]], leaf_density: [0.6, 0.9], grass_rgb: [[0.28, 0.36], [0.50, 0.60], [0.14, 0.22]]}
    summer:       {weight: 2.0, leaf_rgb: [[0.16, 0.26], [0.40, 0.54], [0.08, 0.16]], leaf_density: [0.9, 1.2], grass_rgb: [[0.28, 0.36], [0.44, 0.54], [0.12, 0.20]]}
    harvest:      {weight: 2.0, leaf_rgb: [[0.22, 0.34], [0.40, 0.52], [0.10, 0.18]], leaf_density: [0.8, 1.1], grass_rgb: [[0.34, 0.44], [0.44, 0.52], [0.18, 0.26]]}
fruit:
  varieties:                     # ground colour, blush colour and blushed fraction of the skin
    red:      {weight: 1.0, base_rgb: [[0.55, 0.70], [0.55, 0.70], [0.15, 0.25]], blush_rgb: [[0.50, 0.70], [0.03, 0.10], [0.04, 0.10]], blush: [0.85, 1.0]}
    bicolour: {weight: 1.5, base_rgb: [[0.55, 0.70], [0.68, 0.80], [0.15, 0.25]], blush_rgb: [[0.55, 0.72], [0.05, 0.14], [0.05, 0.10]], blush: [0.3, 0.75]}
    green:    {weight: 1.0, base_rgb: [[0.40, 0.55], [0.62, 0.78], [0.15, 0.28]], blush_rgb: [[0.55, 0.65], [0.30, 0.40], [0.10, 0.15]], blush: [0.0, 0.08]}
    yellow:   {weight: 1.0, base_rgb: [[0.78, 0.90], [0.70, 0.82], [0.18, 0.32]], blush_rgb: [[0.75, 0.85], [0.40, 0.50], [0.12, 0.20]], blush: [0.0, 0.15]}
  diameter_mm: [55.0, 88.0]      # mean fruit diameter of the orchard
  diameter_spread: [0.03, 0.08]  # relative standard deviation per fruit
  apples_per_tree: [0.0, 250.0]  # times the age's fruit_load
  p_fruitless_scene: 0.08        # no apple in the whole tile
  p_fruitless_tree: 0.12         # a tree without fruit in a fruiting scene
  cluster: [0.1, 0.5]            # probability that an apple touches a neighbour
ground:
  types:                         # grass: soil strip + grass alley; bare: soil only; mulch: dark strip
    grass: {weight: 3.0, strip: [0.35, 0.8], tuft_density: [40.0, 160.0]}
    bare:  {weight: 1.0, strip: [1.0, 1.0], tuft_density: [0.0, 10.0]}
    mulch: {weight: 1.0, strip: [0.5, 0.9], tuft_density: [20.0, 100.0]}
  soil_rgb: [[0.32, 0.50], [0.24, 0.38], [0.16, 0.26]]
  mulch_rgb: [[0.22, 0.34], [0.16, 0.24], [0.10, 0.16]]
  slope_deg: [0.0, 6.0]
structure:
  p_poles: 0.85                  # a trellis (poles and wires) at all
  pole_spacing: [3.0, 10.0]      # m
  pole_height: [2.8, 3.8]
  pole_radius: [0.035, 0.06]
  wires: [0.0, 4.0]              # count (rounded)
  p_hail_net: 0.25
  net_cover: [0.08, 0.25]        # fraction of the net surface that stops a ray
  net_height: [0.3, 0.8]         # m above the pole tops at the ridge
light:
  sun_elevation: [25.0, 70.0]
  sun_azimuth: [0.0, 360.0]
  ambient: [0.45, 0.7]
  direct: [0.45, 0.75]
  shadow: [0.55, 0.9]            # fraction of the direct light missing in shadow
  tint: [0.92, 1.08]             # per channel colour temperature
sensor:
  density: [0.3, 3.0]            # times --points
  range_noise: [0.5, 3.0]        # times the profile's range and position noise
  mixed_pixels: [0.0, 0.5]       # share of edge returns that become mixed pixels (TLS, UGV)
  beam_divergence: [0.5, 3.0]    # mrad, footprint for mixed pixels
  drift: [0.0, 0.015]            # m, registration drift per scan / frame
  sfm_smear: [0.0, 0.02]         # m along the view ray (SFM, UAV)
  sfm_holes: [0.0, 0.25]         # share of the surface lost in holes (SFM, UAV)
intensity:                       # LiDAR return: reflectance * cos(incidence)^k * (r_ref / r)^a * noise
  reflectance:
    leaf:  [0.40, 0.60]
    apple: [0.45, 0.70]
    bark:  [0.25, 0.40]
    soil:  [0.18, 0.30]
    grass: [0.40, 0.60]
    pole:  [0.30, 0.50]
    net:   [0.03, 0.10]
  range_exponent: [1.0, 2.0]
  incidence_exponent: [0.5, 1.5]
  noise: [0.02, 0.08]            # relative speckle
