"""Stage 5: training, evaluation and coverage on the outputs of gen-gt and precompute-depth.

``batches`` (what the model gets of a sample, augmentations, data order), ``config`` (TrainConfig),
``loop`` (``laptnet train``), ``checkpoint`` (spec §7), ``metrics`` (dataset-level IoU, spec §5),
``evaluate`` (``laptnet eval``), ``coverage`` (``laptnet coverage``).
"""
