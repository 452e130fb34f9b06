"""(7) ``laptnet train`` only: stage.py (the command: options, resume, the run folder's lock),
loop.py (steps, validation, checkpoints), checkpoint.py (spec §7), config.py (TrainConfig)."""
