"""The one image-preprocessing config shared by ``precompute-depth`` and training (spec §4).

Depth maps are computed in the coordinates of the *preprocessed* image (resized by ``r``, then
cropped to ``final_dim``). Training resizes and crops its images with the same object, so image
features and depth cells line up by construction. The config is written into every depth
manifest (and checkpoint) and compared on load; a difference is a :class:`LaptnetError`.

Pixel convention: a point at continuous image position (u, v) lies in pixel (floor(v), floor(u)),
i.e. pixel (i, j) covers ``[j, j+1) x [i, i+1)``. Resizing by r maps that continuous position to
(r u, r v) (Lift-Splat-Shoot convention, and cv2's when the resized size is r times the original).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from laptnet_cli.errors import LaptnetError

#: Default network input size (fH, fW), the Lift-Splat-Shoot / LAPTNet setting.
DEFAULT_FINAL_DIM = (128, 352)
#: Lift-Splat-Shoot evaluation crop: keep the rows just above the bottom 11 % of the resized image.
LSS_BOTTOM_PCT = 0.11


def _lss_resize(image_size, final_dim) -> float:
    (width, height), (f_h, f_w) = image_size, final_dim
    return max(f_h / height, f_w / width)


def _lss_crop(image_size, final_dim, resize) -> tuple[int, int, int, int]:
    """Spec §4 crop for a given resize: centred horizontally, bottom-anchored vertically."""
    (width, height), (f_h, f_w) = image_size, final_dim
    new_w, new_h = int(width * resize), int(height * resize)
    y0 = int((1 - LSS_BOTTOM_PCT) * new_h) - f_h
    x0 = int(max(0, new_w - f_w) / 2)
    return (x0, y0, x0 + f_w, y0 + f_h)


def check_factors(final_dim, factors, option: str = "--downsample") -> tuple[int, ...]:
    """Distinct positive integer factors that divide both fH and fW (order kept); LaptnetError otherwise."""
    factors = tuple(factors)
    if not factors:
        raise LaptnetError(f"{option}: at least one factor is needed")
    out = []
    f_h, f_w = (int(v) for v in final_dim)
    for d in factors:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or int(d) <= 0:
            raise LaptnetError(f"{option}: factor must be a positive integer, got {d!r}")
        d = int(d)
        if f_h % d or f_w % d:
            raise LaptnetError(
                f"{option}: factor {d} does not divide the final size {f_h} x {f_w} "
                f"(fH and fW must be multiples of every factor)"
            )
        if d in out:
            raise LaptnetError(f"{option}: factor {d} given twice")
        out.append(d)
    return tuple(out)


#: How errors name each field of a config built from options (a manifest's names its file and key).
_OPTION_NAMES = {"image_size": "preprocessing image_size", "final_dim": "--final-dim", "resize": "--resize",
                 "crop": "--crop"}


def _validated(image_size, final_dim, resize, crop, names: dict) -> tuple:
    """The four fields checked and normalised; errors start with ``names[field]``."""

    def ints(name, value, n):
        try:
            vals = tuple(int(v) for v in value)
            same = all(float(v) == float(i) for v, i in zip(value, vals, strict=True))
        except (TypeError, ValueError):
            raise LaptnetError(f"{names[name]}: expected {n} integers, got {value!r}") from None
        if len(vals) != n or not same:
            raise LaptnetError(f"{names[name]}: expected {n} integers, got {value!r}")
        return vals

    image_size = ints("image_size", image_size, 2)
    final_dim = ints("final_dim", final_dim, 2)
    crop = ints("crop", crop, 4)
    if min(image_size) <= 0:
        raise LaptnetError(f"{names['image_size']}: must be positive, got {list(image_size)}")
    if min(final_dim) <= 0:
        raise LaptnetError(f"{names['final_dim']}: must be positive, got {list(final_dim)}")
    try:
        resize_value = float(resize)
    except (TypeError, ValueError):
        raise LaptnetError(f"{names['resize']}: expected a number, got {resize!r}") from None
    if not (math.isfinite(resize_value) and resize_value > 0):
        raise LaptnetError(f"{names['resize']}: must be a positive finite number, got {resize!r}")
    x0, y0, x1, y1 = crop
    if (x1 - x0, y1 - y0) != (final_dim[1], final_dim[0]):
        raise LaptnetError(
            f"{names['crop']}: box {list(crop)} is {x1 - x0} x {y1 - y0} pixels but the final size "
            f"{final_dim[0]} x {final_dim[1]} (fH x fW) needs {final_dim[1]} x {final_dim[0]} (width x height)"
        )
    return image_size, final_dim, resize_value, crop


@dataclass(frozen=True)
class ImagePreprocessing:
    """Resize by ``resize``, then crop ``crop = (x0, y0, x1, y1)`` (resized pixels) to ``final_dim``.

    ``image_size`` is the source image (W, H); ``final_dim`` is (fH, fW) as in the spec.
    Build the default with :meth:`lss_eval`.
    """

    image_size: tuple[int, int]
    final_dim: tuple[int, int]
    resize: float
    crop: tuple[int, int, int, int]

    def __post_init__(self):
        image_size, final_dim, resize, crop = _validated(self.image_size, self.final_dim, self.resize, self.crop,
                                                         _OPTION_NAMES)
        object.__setattr__(self, "image_size", image_size)
        object.__setattr__(self, "final_dim", final_dim)
        object.__setattr__(self, "resize", resize)
        object.__setattr__(self, "crop", crop)

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def lss_eval(cls, image_size, final_dim=DEFAULT_FINAL_DIM, resize=None, crop=None) -> ImagePreprocessing:
        """The Lift-Splat-Shoot evaluation transform for an image of ``image_size = (W, H)``.

        ``resize`` and ``crop`` override the spec §4 formulas; without ``crop`` the crop follows
        the formula for the (possibly given) resize. 1600x900 -> r = 0.22, crop (0, 48, 352, 176).
        """
        image_size = tuple(image_size)
        final_dim = tuple(final_dim)
        if len(image_size) != 2 or min(image_size) <= 0:
            raise LaptnetError(f"preprocessing image_size: expected positive (W, H), got {list(image_size)}")
        if len(final_dim) != 2 or min(final_dim) <= 0:
            raise LaptnetError(f"--final-dim: expected two positive integers fH fW, got {list(final_dim)}")
        if resize is None:
            resize = _lss_resize(image_size, final_dim)
        elif not (isinstance(resize, (int, float)) and math.isfinite(resize) and resize > 0):
            raise LaptnetError(f"--resize: must be a positive finite number, got {resize!r}")
        if crop is None:
            crop = _lss_crop(image_size, final_dim, resize)
        return cls(image_size, final_dim, resize, tuple(crop))

    @property
    def resized_size(self) -> tuple[int, int]:
        """(W, H) of the image after resizing, before the crop (spec: ``(int(W r), int(H r))``)."""
        return (int(self.image_size[0] * self.resize), int(self.image_size[1] * self.resize))

    # --- geometry ------------------------------------------------------------------------------
    def scale_matrix(self) -> np.ndarray:
        """``S = [[r, 0, -x0], [0, r, -y0], [0, 0, 1]]`` (float64)."""
        r, (x0, y0) = self.resize, self.crop[:2]
        return np.array([[r, 0.0, -x0], [0.0, r, -y0], [0.0, 0.0, 1.0]], dtype=np.float64)

    def intrinsics(self, K) -> np.ndarray:
        """Intrinsics of the preprocessed image, ``K' = S K`` (float64); works on (..., 3, 3)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape[-2:] != (3, 3):
            raise LaptnetError(f"camera intrinsic: expected a 3x3 matrix, got shape {K.shape}")
        return self.scale_matrix() @ K

    def check_factors(self, factors, option: str = "--downsample") -> tuple[int, ...]:
        """Validate downsample factors against this config's final size (see :func:`check_factors`)."""
        return check_factors(self.final_dim, factors, option)

    def pooled_shape(self, factor: int) -> tuple[int, int]:
        """(fH / d, fW / d), after :meth:`check_factors`."""
        (d,) = self.check_factors([factor])
        return (self.final_dim[0] // d, self.final_dim[1] // d)

    # --- images ---------------------------------------------------------------------------------
    def apply_to_image(self, image: np.ndarray, interpolation=None) -> np.ndarray:
        """Resize then crop an (H, W[, C]) image to (fH, fW[, C]); crop areas outside are zero.

        Uses cv2 (INTER_AREA when shrinking, INTER_LINEAR when enlarging unless given); cv2 maps
        continuous pixel positions by the resize ratio, which keeps K' exact up to int rounding
        of the resized size.
        """
        import cv2

        image = np.asarray(image)
        if image.ndim not in (2, 3) or (image.shape[1], image.shape[0]) != self.image_size:
            raise LaptnetError(
                f"image: expected {self.image_size[0]} x {self.image_size[1]} (W x H) for this "
                f"preprocessing, got shape {image.shape}"
            )
        if interpolation is None:
            interpolation = cv2.INTER_AREA if self.resize < 1 else cv2.INTER_LINEAR
        resized = cv2.resize(image, self.resized_size, interpolation=interpolation)
        if resized.ndim < image.ndim:  # cv2 drops a trailing channel axis of size 1
            resized = resized[..., None]
        return self.crop_resized(resized)

    def crop_resized(self, resized: np.ndarray) -> np.ndarray:
        """The crop box of an image already resized to :attr:`resized_size`: (fH, fW[, C]), zero
        where the box reaches outside it. (Training decodes JPEGs at reduced size and resizes them
        itself, then crops here.)"""
        x0, y0, x1, y1 = self.crop
        f_h, f_w = self.final_dim
        out = np.zeros((f_h, f_w) + resized.shape[2:], dtype=resized.dtype)
        rw, rh = resized.shape[1], resized.shape[0]
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, rw), min(y1, rh)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = resized[sy0:sy1, sx0:sx1]
        return out

    # --- (de)serialisation and comparison --------------------------------------------------------
    def to_dict(self) -> dict:
        """The manifest's ``preprocessing`` block (spec §4)."""
        return {
            "image_size": list(self.image_size),
            "final_dim": list(self.final_dim),
            "resize": self.resize,
            "crop": list(self.crop),
        }

    @classmethod
    def from_dict(cls, data, source: str = "preprocessing") -> ImagePreprocessing:
        """Inverse of :meth:`to_dict`; ``source`` names the file in error messages, which name the
        manifest key (``preprocessing.crop``), not the option that made it."""
        if not isinstance(data, dict):
            raise LaptnetError(f"{source}: 'preprocessing' must be an object, got {type(data).__name__}")
        missing = [k for k in ("image_size", "final_dim", "resize", "crop") if k not in data]
        if missing:
            raise LaptnetError(f"{source}: preprocessing block lacks {', '.join(missing)}")
        names = {key: f"{source}: key 'preprocessing.{key}'" for key in _OPTION_NAMES}
        fields = _validated(data["image_size"], data["final_dim"], data["resize"], data["crop"], names)
        return cls(*fields)

    def differences(self, other: ImagePreprocessing) -> list[str]:
        """Human-readable field differences ``name: mine vs other`` (empty when equal)."""
        out = []
        for name in ("image_size", "final_dim", "resize", "crop"):
            a, b = getattr(self, name), getattr(other, name)
            same = math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0) if name == "resize" else a == b
            if not same:
                fmt = (lambda v: f"{v:g}") if name == "resize" else (lambda v: str(list(v)))
                out.append(f"{name} {fmt(a)} vs {fmt(b)}")
        return out

    def ensure_same(self, recorded: ImagePreprocessing, where: str) -> None:
        """Raise LaptnetError if ``recorded`` (e.g. a manifest's) differs from this config.

        The message names ``where`` (the file) and every differing field, requested vs recorded.
        """
        diffs = self.differences(recorded)
        if diffs:
            raise LaptnetError(
                f"{where}: recorded image preprocessing differs from the requested one "
                f"(requested vs recorded: {'; '.join(diffs)})"
            )
