# A registered terrestrial laser scan (or any cloud) of a block: PLY, LAS or LAZ.
# orchard-yield run scan.laz -w runs/blockA --pipeline pipelines/tls_scan.yaml
name: tls-scan
description: A registered TLS cloud to per-tree counts
input: cloud
stages:
  tile:
    tile_size: 16.0         # metres, the core of a tile
    overlap: 4.0            # metres, half on each side: a whole crown around every core point
  segment:
    workers: 2
  count:
    density: 0.808
  report:
    title: TLS scan
