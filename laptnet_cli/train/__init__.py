"""(7) ``laptnet train`` only: stage.py (the command: options, resume, the run folder's lock),
state.py (TrainState, RunContext), loop.py (steps, validation, checkpoints), config.py
(TrainConfig), run_folder.py (the names of RUN/)."""
