"""Camera images of a dataset: JPEG reading (stored pixels, no EXIF rotation) and the reduced decode.

Beside lidar.py: the two sensor files a sample points at. Every image laptnet reads (train, eval,
viz) goes through :func:`read_image`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError


# --- images -----------------------------------------------------------------------------------------
def reduced_decode_factor(preprocessing) -> int:
    """The largest k in (8, 4, 2, 1) with resize * k <= 1: decode the JPEG at 1/k, then shrink.

    libjpeg's scaled decode (``cv2.IMREAD_REDUCED_COLOR_k``) maps the image onto a k times
    smaller one with the same continuous pixel geometry, so the remaining resize by ``r * k`` lands
    every pixel where a full decode resized by ``r`` would: K' is unchanged. It is several times
    faster than decoding 1600 x 900 pixels to throw most away. Needs image sides divisible by k.
    """
    width, height = preprocessing.image_size
    for k in (8, 4, 2):
        if preprocessing.resize * k <= 1.0 and width % k == 0 and height % k == 0:
            return k
    return 1


_REDUCED_FLAGS = {1: None, 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}


def read_image(path, flag=None) -> np.ndarray:
    """BGR uint8 (H, W, 3) of the image file at ``path`` (``flag``: a ``cv2.IMREAD_*`` flag, colour by
    default, always with ``IMREAD_IGNORE_ORIENTATION``: the stored pixels, whatever the EXIF
    Orientation tag says); LaptnetError naming the file when it is missing, truncated or not decodable.

    Why not ``cv2.imread`` alone: libjpeg decodes a truncated JPEG "successfully", greying out the
    missing rows with only a warning on stderr. A JPEG must end with its end-of-image marker.
    """
    import cv2

    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise LaptnetError(f"{path}: image file missing") from None
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not len(data):
        raise LaptnetError(f"{path}: empty image file (0 bytes)")
    if data[:2].tobytes() == b"\xff\xd8" and not data[-64:].tobytes().rstrip(b"\x00\r\n\t ").endswith(b"\xff\xd9"):
        raise LaptnetError(f"{path}: truncated JPEG (no end-of-image marker)")
    # The stored pixels, as PIL and the devkit read them: never rotated by an EXIF Orientation tag.
    image = cv2.imdecode(data, (cv2.IMREAD_COLOR if flag is None else flag) | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise LaptnetError(f"{path}: not a readable image (corrupt?)")
    return image


def load_image(path, preprocessing, factor: int | None = None) -> np.ndarray:
    """RGB uint8 (fH, fW, 3): the JPEG at ``path`` decoded (at 1/k when it can) then resized and
    cropped as ``preprocessing`` says. LaptnetError naming the file when it cannot be decoded."""
    import cv2

    k = reduced_decode_factor(preprocessing) if factor is None else factor
    flag = cv2.IMREAD_COLOR if k == 1 else getattr(cv2, _REDUCED_FLAGS[k])
    image = read_image(path, flag)
    width, height = preprocessing.image_size
    if (image.shape[1], image.shape[0]) != (width // k, height // k):
        raise LaptnetError(
            f"{path}: image is {image.shape[1] * k} x {image.shape[0] * k} but the depth maps were made for "
            f"{width} x {height}"
        )
    resized = cv2.resize(image, preprocessing.resized_size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(preprocessing.crop_resized(resized)[:, :, ::-1])  # BGR -> RGB
