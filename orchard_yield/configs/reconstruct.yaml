# Defaults of `orchard-yield reconstruct` (orchard_yield/reconstruct/stage.py: ReconstructOptions).
# Command-line options override these. Pass a copy with your changes via --config.
reconstruct:
  sensor: uav                 # uav | ugv (UGV: sequential matching; give --camera-params)
  camera_model: null          # null: SIMPLE_RADIAL, or inferred from the number of camera_params
  camera_params: null         # calibrated intrinsics in original-image pixels, e.g. [fx, fy, cx, cy]; kept fixed
  refine_intrinsics: null     # null: refine unless camera_params are given
  matcher: auto               # auto | exhaustive | sequential | spatial (auto: UGV sequential, ≤ 80 images exhaustive, GPS spatial)
  exhaustive_max_images: 80
  sequential_overlap: 10      # neighbours matched in a sequence (plus quadratic steps)
  max_ratio: 0.8              # SIFT ratio test
  mapper: incremental         # incremental | global (see benchmarks/bench_reconstruct.py)
  join_models: true           # incremental: frames left out of the largest model (a gap in a drive) are registered into it with relaxed thresholds
  max_image_size: 1600        # SIFT longest side in pixels
  max_num_features: 8192
  use_gps: true               # EXIF GPS → similarity alignment to local metric coordinates
  crs: enu                    # enu (origin at the first photo, recorded) | utm (offset recorded)
  gps_max_error: 5.0          # metres, RANSAC threshold of the GPS alignment
  gps_max_scale_error: 0.05   # GPS sets the scale only when sure of it to 5 % (error / (camera spread × √n)); else NOT metric
  scale_from: null            # without GPS: height:1.5 (camera height, m) or distance:A.jpg,B.jpg,2.0
  video_fps: 2.0              # a video: frames kept per second (the sharpest of each 1/fps slot), or motion
  video_motion: 0.08          # video_fps motion: keep a frame once the median optical flow reaches 0.08 × the image size
  video_min_sharpness: 0.5    # a video: frames below 0.5 × the median sharpness (Laplacian variance) are dropped
  dense: true                 # dense cloud (CPU StereoSGBM, or CUDA patch-match when pycolmap has CUDA)
  dense_max_image_size: 640
  dense_neighbours: 2
  dense_voxel: null           # metres; null: about 1.5 dense pixels
  min_images: 3
  min_registered_fraction: 0.5
  seed: 0
  threads: null               # null: all cores
  step_timeout_s: null
