# A ground robot driving one row with a calibrated camera (RealSense-like), frames in order.
# orchard-yield run ROW_FRAMES/ -w runs/row12 --pipeline pipelines/ugv_row.yaml
name: ugv-row
description: UGV side-view frames of one row to per-tree counts
input: images
stages:
  reconstruct:
    sensor: ugv
    matcher: sequential
    # calibrated intrinsics are strongly advised for UGV (kept fixed), e.g.
    # camera_model: PINHOLE
    # camera_params: [615.0, 615.0, 320.0, 240.0]
    dense: true
  tile:
    tile_size: 16.0         # metres, the core of a tile
    overlap: 4.0            # metres, half on each side: a whole crown around every core point
  segment:
    workers: 2              # tiles in parallel processes (one core each)
  count:
    density: 0.808
  report:
    title: UGV row
