"""Decoded camera images kept in memory after their first read (``laptnet train --image-cache``).

Training reads every image once an epoch; at the demo sizes decoding and resizing the JPEGs is
about a fifth of a CPU step (docs/train.md). The cache keeps the preprocessed uint8 images
(3, fH, fW), channels first, of the first samples read, until its byte budget is spent, then keeps what it has:
training visits every sample once an epoch, so an evicting cache smaller than the dataset would
hit nothing, while a full one still serves its share of every epoch. The images are exactly those
a fresh read gives (decoding is deterministic), so results do not depend on the cache.
"""

from __future__ import annotations

import numpy as np


class ImageCache:
    """{image file: preprocessed uint8 image}, filled until ``budget`` bytes; one per process."""

    def __init__(self, budget: int):
        self.budget, self.used, self._images = int(budget), 0, {}

    def get(self, key, load) -> np.ndarray:
        """The image of ``key`` (read only), from the cache or ``load()`` (kept when it fits).
        A failing ``load`` raises and caches nothing."""
        image = self._images.get(key)
        if image is None:
            image = load()
            if self.used + image.nbytes <= self.budget:
                image.setflags(write=False)
                self._images[key] = image
                self.used += image.nbytes
        return image

    def __len__(self) -> int:
        return len(self._images)

    def __getstate__(self):  # a loader process fills its own (a copy would double the memory)
        return {"budget": self.budget, "used": 0, "_images": {}}
