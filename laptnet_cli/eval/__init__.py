"""(8) ``laptnet eval``: IoU of checkpoints by scene condition and range band. metrics.py (the IoU
counts), regions.py (range bands), predict.py (one forward pass shared with viz and validation),
predictions.py (``--save-predictions``), report.py (JSON, CSV, table), stage.py (the command)."""
