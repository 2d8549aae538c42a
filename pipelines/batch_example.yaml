# Batch report: blocks, rows and dates, each date one workspace (a folder where `count` has run).
# orchard-yield report --batch pipelines/batch_example.yaml [--out DIR]
# Paths are relative to this file. Dates are YYYY-MM-DD (the scan date).
title: "Hof Example — apple yield forecast 2026"
out: ../reports/2026            # --out overrides it
blocks:
  - block: A                    # letters, digits, space . _ + - (used in folder names)
    rows: [1, 2]                # optional: only these rows (row numbers from `count`); default all
    dates:
      - date: 2026-07-15
        workspace: ../runs/blockA_2026-07-15
      - date: 2026-08-20
        workspace: ../runs/blockA_2026-08-20
  - block: B
    dates:
      - date: 2026-08-20
        workspace: ../runs/blockB_2026-08-20
        # rows: [3]             # a date may narrow the rows too
