# A UAV flight: nadir and oblique photos with GPS in EXIF → georeferenced cloud → per-tree counts.
# orchard-yield run FLIGHT_IMAGES/ -w runs/blockA_2026-08-20 --pipeline pipelines/uav_flight.yaml
name: uav-flight
description: UAV photos (nadir + 45°/135° obliques at ~20 m) to per-tree counts
input: images
stages:
  reconstruct:
    sensor: uav
    matcher: auto          # spatial when the photos carry GPS, else exhaustive
    mapper: incremental
    max_image_size: 1600
    dense: true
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
