"""(7) ``laptnet train`` only: stage.py (the command: options, resume, the run folder's lock),
state.py (TrainState, RunContext), loop.py (steps, validation, checkpoints), config.py
(TrainConfig). The run folder's names are laptnet_cli/run_folder.py's, which eval, viz and verify
read too."""
