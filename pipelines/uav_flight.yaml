# A UAV flight: nadir and oblique photos with GPS in EXIF → georeferenced cloud → per-tree counts.
# orchard-yield run FLIGHT_IMAGES/ -w runs/blockA_2026-08-20 --pipeline pipelines/uav_flight.yaml
name: uav-flight
description: UAV photos (nadir + 45°/135° obliques, low enough that apples span several pixels) to per-tree counts
input: images
stages:
  reconstruct:
    sensor: uav
    matcher: auto          # spatial when the photos carry GPS, else exhaustive
    mapper: incremental
    max_image_size: 1600
    dense: true
    dense_max_image_size: 960  # px; fruit must span several dense pixels: at 960 a 63 mm apple seen from 8 m
                               # does (the example: 77 fruits found), at 640 (the stage default) it does not (4)
    threads: 1             # reruns as alike as pycolmap allows (docs/benchmarks.md); null (all cores) is faster
                           # but pycolmap's parallel extraction/matching/mapping differ run to run
  tile:
    tile_size: 16.0         # metres, the core of a tile
    overlap: 4.0            # metres, half on each side: a whole crown around every core point
  segment:
    workers: 2              # tiles in parallel processes (one core each)
  count:
    density: 0.808         # g/cm³
  report:
    title: UAV flight
