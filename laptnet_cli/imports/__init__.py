"""``laptnet import-checkpoint``: the field's trained models as laptnet checkpoints (spec §7).

lss.py (a Lift-Splat-Shoot state dict -> laptnet's lss model config and weights, no file I/O) and
stage.py (the command: read the file safely, write the checkpoint by the write rule).
"""
