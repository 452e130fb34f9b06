"""(6) What every model consumer is fed: the cross-checked inputs (inputs.py), one sample read
from GT, depth and images (reader.py), augmentations (augment.py), the order of training and its
random draws (order.py), batches and their move to the device (collate.py), and the one forward pass of a batch
through a model (forward.py)."""
