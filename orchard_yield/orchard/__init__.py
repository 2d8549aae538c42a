"""The orchard's structure and its fruit, from labelled points: rows, tree delineation, fruit verification,
fruit sizes and kilograms, hand-count calibration. Pure computations; the stages do the file I/O."""
