# Held-out "shifted" ranges (docs/synth.md): every interval lies outside the training interval of
# the same parameter in ranges.yaml (touching at most at an end point), except the sun azimuth;
# seasons and apple varieties are ones the training ranges do not have.
#   orchard-yield synth OUT --random --ranges shifted --split test
name: shifted
scene:
  tile_length: [8.0, 10.0]
  row_spacing: [4.2, 5.0]
  forms:
    spindle:   {weight: 3.0, tree_spacing: [1.4, 2.0], height: [3.6, 4.2]}
    wall:      {weight: 2.0, tree_spacing: [1.0, 1.3], height: [3.2, 3.6], thickness: [0.7, 0.9]}
    v_trellis: {weight: 1.5, tree_spacing: [1.1, 1.5], height: [3.4, 3.8], v_angle: [24.0, 32.0]}
    vase:      {weight: 1.5, tree_spacing: [2.5, 3.0], height: [1.8, 2.2], scaffold_angle: [55.0, 65.0]}
  ages:
    young:  {weight: 1.0, height_scale: [0.75, 0.85], trunk_diameter: [0.035, 0.04], leaf_density: [0.7, 0.8], fruit_load: [0.3, 0.4], gnarl: [0.02, 0.03]}
    mature: {weight: 3.0, height_scale: [1.05, 1.12], trunk_diameter: [0.09, 0.10], leaf_density: [1.3, 1.5], fruit_load: [1.0, 1.0], gnarl: [0.04, 0.05]}
    old:    {weight: 1.0, height_scale: [1.15, 1.25], trunk_diameter: [0.18, 0.22], leaf_density: [1.5, 1.7], fruit_load: [1.0, 1.0], gnarl: [0.08, 0.11]}
  seasons:
    spring:      {weight: 1.0, leaf_rgb: [[0.34, 0.42], [0.62, 0.72], [0.20, 0.28]], leaf_density: [0.45, 0.6], grass_rgb: [[0.36, 0.44], [0.60, 0.68], [0.22, 0.30]]}
    late_autumn: {weight: 1.0, leaf_rgb: [[0.40, 0.55], [0.52, 0.60], [0.18, 0.26]], leaf_density: [0.6, 0.8], grass_rgb: [[0.44, 0.52], [0.52, 0.58], [0.26, 0.32]]}
fruit:
  varieties:
    pink:     {weight: 1.0, base_rgb: [[0.70, 0.78], [0.80, 0.88], [0.25, 0.32]], blush_rgb: [[0.72, 0.85], [0.14, 0.24], [0.20, 0.30]], blush: [0.75, 0.85]}
    russet:   {weight: 1.0, base_rgb: [[0.48, 0.55], [0.38, 0.48], [0.08, 0.15]], blush_rgb: [[0.45, 0.50], [0.20, 0.30], [0.10, 0.12]], blush: [0.15, 0.3]}
    dark_red: {weight: 1.0, base_rgb: [[0.45, 0.55], [0.45, 0.55], [0.10, 0.15]], blush_rgb: [[0.30, 0.50], [0.00, 0.03], [0.01, 0.04]], blush: [0.95, 1.0]}
  diameter_mm: [88.0, 95.0]
  diameter_spread: [0.08, 0.11]
  apples_per_tree: [250.0, 300.0]
  p_fruitless_scene: 0.08
  p_fruitless_tree: 0.12
  cluster: [0.5, 0.7]
ground:
  types:
    grass: {weight: 3.0, strip: [0.8, 1.0], tuft_density: [160.0, 220.0]}
    bare:  {weight: 1.0, strip: [1.0, 1.0], tuft_density: [10.0, 20.0]}
    mulch: {weight: 1.0, strip: [0.9, 1.1], tuft_density: [100.0, 140.0]}
  soil_rgb: [[0.50, 0.60], [0.38, 0.44], [0.26, 0.32]]
  mulch_rgb: [[0.34, 0.40], [0.24, 0.30], [0.16, 0.20]]
  slope_deg: [6.0, 10.0]
structure:
  p_poles: 0.85
  pole_spacing: [10.0, 14.0]
  pole_height: [3.8, 4.5]
  pole_radius: [0.06, 0.08]
  wires: [4.0, 6.0]
  p_hail_net: 0.25
  net_cover: [0.25, 0.4]
  net_height: [0.8, 1.2]
light:
  sun_elevation: [10.0, 25.0]
  sun_azimuth: [0.0, 360.0]      # shared: a direction, not a range to extrapolate
  ambient: [0.3, 0.45]
  direct: [0.75, 0.9]
  shadow: [0.9, 1.0]
  tint: [1.08, 1.15]
sensor:
  density: [0.2, 0.3]
  range_noise: [3.0, 4.0]
  mixed_pixels: [0.5, 0.7]
  beam_divergence: [3.0, 4.0]
  drift: [0.015, 0.025]
  sfm_smear: [0.02, 0.03]
  sfm_holes: [0.25, 0.35]
intensity:
  reflectance:
    leaf:  [0.60, 0.70]
    apple: [0.70, 0.80]
    bark:  [0.40, 0.50]
    soil:  [0.30, 0.38]
    grass: [0.60, 0.70]
    pole:  [0.50, 0.60]
    net:   [0.10, 0.15]
  range_exponent: [2.0, 2.5]
  incidence_exponent: [1.5, 2.0]
  noise: [0.08, 0.12]
