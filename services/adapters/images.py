"""Image conversions the original LIBERO evaluators apply before a frame reaches their model.

Each function is pure (uint8 HWC in, uint8 HWC out) and reproduces one step of an evaluator:

- `rotate_180`: every common LIBERO evaluator turns robosuite's frames upside down
  (`img[::-1, ::-1]`). `sim_worker.env` already does this for every camera, so the adapters do
  NOT call it again; it is here so tests can check that convention against raw frames.
- `resize_with_pad`: openpi's `openpi_client.image_tools.resize_with_pad` (PIL re-implementation
  of `tf.image.resize_with_pad`): keep the aspect ratio, bilinear, zero padding, centred.
- `jpeg_round_trip`, `resize_lanczos`: OpenVLA's `resize_image` (RLDS builder JPEG encode +
  decode at TF's default quality 95, then `tf.image.resize(..., "lanczos3", antialias=True)`,
  rounded and clipped). PIL's LANCZOS filter is the same antialiased Lanczos-3 kernel; the
  result differs from TensorFlow's float implementation by at most one grey level.
- `center_crop`: OpenVLA's `crop_and_resize` for checkpoints trained with random-crop
  augmentation: a centred box of `scale` of the AREA (side sqrt(scale)), resampled back to the
  input size with `tf.image.crop_and_resize`'s bilinear sampling grid, in float [0, 1], then
  `tf.image.convert_image_dtype(..., uint8, saturate=True)`.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

#: TensorFlow's `tf.image.encode_jpeg` default quality, which the RLDS dataset builders used.
JPEG_QUALITY = 95
#: OpenVLA's LIBERO evaluator: crop a box of 0.9 of the image area when center_crop is on.
CROP_AREA = 0.9


def _check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be uint8 [height, width, 3], got {image.dtype} {image.shape}")
    return image


def rotate_180(image: np.ndarray) -> np.ndarray:
    """The frame turned by 180 degrees (both axes flipped), contiguous."""
    return np.ascontiguousarray(_check_image(image)[::-1, ::-1])


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """openpi's resize_with_pad for one image: scale to fit (bilinear), pad with zeros to
    height x width, resized image centred (padding split with the odd pixel after). An image
    already of that size is returned unchanged."""
    image = _check_image(image)
    cur_height, cur_width = image.shape[:2]
    if (cur_height, cur_width) == (height, width):
        return image
    ratio = max(cur_width / width, cur_height / height)
    resized_height, resized_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = Image.fromarray(image).resize((resized_width, resized_height), resample=Image.BILINEAR)
    out = np.zeros((height, width, 3), dtype=np.uint8)
    top = max(0, int((height - resized_height) / 2))
    left = max(0, int((width - resized_width) / 2))
    out[top : top + resized_height, left : left + resized_width] = np.asarray(resized)
    return out


def jpeg_round_trip(image: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """Encode as JPEG and decode again (the compression artefacts the training data had)."""
    buffer = io.BytesIO()
    Image.fromarray(_check_image(image)).save(buffer, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))


def resize_lanczos(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Antialiased Lanczos-3 resize to height x width, rounded to uint8."""
    image = _check_image(image)
    return np.asarray(Image.fromarray(image).resize((width, height), resample=Image.LANCZOS))


def center_crop(image: np.ndarray, scale: float = CROP_AREA) -> np.ndarray:
    """The centred box of `scale` of the image's area, bilinearly resampled back to the image's
    size exactly as `tf.image.crop_and_resize` samples it (see module docstring)."""
    image = _check_image(image)
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"crop scale must be in (0, 1], got {scale}")
    height, width = image.shape[:2]
    side = float(np.clip(np.sqrt(np.float32(scale)), 0.0, 1.0))
    offset = (1.0 - side) / 2.0
    ys = _crop_grid(offset, offset + side, height, height)
    xs = _crop_grid(offset, offset + side, width, width)
    pixels = image.astype(np.float32) / np.float32(255.0)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, height - 1), np.minimum(x0 + 1, width - 1)
    dy = (ys - y0).astype(np.float32)[:, None, None]
    dx = (xs - x0).astype(np.float32)[None, :, None]
    # As the TF kernel: interpolate along x first, then between the two rows along y.
    left = pixels[:, x0]
    across = left + (pixels[:, x1] - left) * dx
    top = across[y0]
    sampled = np.clip(top + (across[y1] - top) * dy, 0.0, 1.0)
    # convert_image_dtype(float -> uint8, saturate=True) multiplies by 255.5 and truncates.
    return np.clip(sampled * 255.5, 0, 255).astype(np.uint8)


def _crop_grid(start: float, end: float, size: int, out_size: int) -> np.ndarray:
    """tf.image.crop_and_resize's sample coordinates along one axis: box edges in normalised
    coordinates mapped onto pixel centres 0 .. size - 1."""
    if out_size == 1:
        return np.array([0.5 * (start + end) * (size - 1)])
    step = (end - start) * (size - 1) / (out_size - 1)
    return start * (size - 1) + np.arange(out_size) * step


def openvla_image(image: np.ndarray, size: int = 224, crop: bool = True) -> np.ndarray:
    """The frame OpenVLA's LIBERO evaluator sends (already rotated by the env): JPEG round trip,
    Lanczos resize to size x size, then the centre crop when the checkpoint was trained with
    image augmentation."""
    out = resize_lanczos(jpeg_round_trip(image), size, size)
    return center_crop(out) if crop else out
