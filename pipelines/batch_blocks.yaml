# Many blocks and dates: each unit is one workspace run with the pipeline, then one report of all.
# orchard-yield run --batch pipelines/batch_blocks.yaml [--dask local:2]
# orchard-yield report --batch pipelines/batch_blocks.yaml   (only the report of finished units)
# A unit may list `rows: [1, 2]`: the report then shows only those rows.
# Paths are relative to this file. A failing unit fails alone; rerun to retry it (finished units are kept).
name: season-2026
pipeline: tls_scan.yaml
title: Example farm — apple yield 2026
out: ../reports/season-2026
units:
  - block: A
    date: 2026-07-15
    input: ../data/blockA_2026-07-15.laz
    workspace: ../runs/blockA_2026-07-15
  - block: A
    date: 2026-08-20
    input: ../data/blockA_2026-08-20.laz
    workspace: ../runs/blockA_2026-08-20
  - block: B
    date: 2026-08-20
    input: ../data/blockB_2026-08-20/images
    workspace: ../runs/blockB_2026-08-20
    pipeline: uav_flight.yaml
