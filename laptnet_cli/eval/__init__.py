"""(8) ``laptnet eval``: IoU of checkpoints by scene condition and range band. inputs.py (what eval is given,
checked), predict.py (eval's pass of a checkpoint), predictions.py (``--save-predictions``), format.py (the
report's JSON and CSV, its one reader and checks), table.py (the printed tables), stage.py (the command);
score.py (``laptnet score``: the same report from two folders in the GT format, no model). What eval shares
with train and coverage lives below both: iou.py (IoUCounts, the one IoU accumulator), regions.py (range
bands), batches/forward.py (the one forward pass of a batch)."""
