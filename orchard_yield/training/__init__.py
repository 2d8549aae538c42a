"""Making and judging models: training, tuning (calibration without retraining), evaluation, metrics and
augmentations. Nothing here runs in the pipeline stages."""
