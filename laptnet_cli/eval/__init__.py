"""(8) ``laptnet eval``: IoU of checkpoints by scene condition and range band. metrics.py (IoUCounts, the
one IoU accumulator), regions.py (range bands), inputs.py (what eval is given, checked), predict.py (one
forward pass shared with viz and validation; eval's pass of a checkpoint), predictions.py
(``--save-predictions``), report.py (JSON, CSV, table), stage.py (the command); score.py (``laptnet score``:
the same report from two folders in the GT format, no model)."""
