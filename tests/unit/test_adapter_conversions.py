"""The adapters' observation and action conversions against the math of the original evaluators.

Expected values come from the originals where they are importable here (openpi-client's
`image_tools.resize_with_pad`, robosuite's `quat2axisangle`, OpenCV's JPEG codec) and otherwise
from straightforward re-statements of TensorFlow's kernels (`scale_and_translate` with
antialiased Lanczos-3, `crop_and_resize` bilinear) written here independently of the
vectorised code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentic_exec.contract import STATE_DIM
from agentic_exec.rotations import quat2axisangle
from services.adapters import images, state


def _image(height=256, width=256, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Smooth structure plus noise, like a rendered scene (pure noise makes every resize look bad).
    y, x = np.mgrid[0:height, 0:width]
    base = np.stack([127 + 100 * np.sin(x / 17.0 + c) * np.cos(y / 23.0 - c) for c in range(3)], axis=-1)
    return np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)


# --- openpi ---------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(256, 256), (128, 200), (300, 180), (224, 224)])
def test_resize_with_pad_is_openpi_clients_own(shape):
    from openpi_client import image_tools

    image = _image(*shape)
    expected = image_tools.resize_with_pad(image, 224, 224)
    ours = images.resize_with_pad(image, 224, 224)
    assert ours.shape == (224, 224, 3) and ours.dtype == np.uint8
    np.testing.assert_array_equal(ours, expected)


def test_resize_with_pad_pads_with_zeros_centred():
    out = images.resize_with_pad(np.full((100, 200, 3), 200, np.uint8), 224, 224)
    assert (out[:56] == 0).all() and (out[-56:] == 0).all() and (out[56:168] == 200).all()


def _robosuite_quat2axisangle(quat):
    """robosuite.utils.transform_utils.quat2axisangle, as openpi's LIBERO example copies it."""
    quat = np.array(quat, dtype=np.float64)
    if quat[3] > 1.0:
        quat[3] = 1.0
    elif quat[3] < -1.0:
        quat[3] = -1.0
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def test_quat2axisangle_matches_robosuite():
    rng = np.random.default_rng(1)
    quats = rng.normal(size=(50, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    try:
        from robosuite.utils.transform_utils import quat2axisangle as original
    except ImportError:  # the sim extra is not installed: the copy above is the reference
        original = _robosuite_quat2axisangle
    for quat in [*quats, np.array([0, 0, 0, 1.0]), np.array([1.0, 0, 0, 0])]:
        np.testing.assert_allclose(quat2axisangle(quat), original(quat.copy()), atol=1e-12)
    # 90 degrees about z; the gripper pointing down (180 degrees about x), as LIBERO starts.
    half = math.sqrt(0.5)
    np.testing.assert_allclose(quat2axisangle([0, 0, half, half]), [0, 0, math.pi / 2], atol=1e-9)
    np.testing.assert_allclose(quat2axisangle([1, 0, 0, 0]), [math.pi, 0, 0], atol=1e-9)


def test_libero_state_is_pos_axis_angle_fingers():
    full = np.arange(STATE_DIM, dtype=np.float32) / 10
    full[3:7] = [0, 0, math.sqrt(0.5), math.sqrt(0.5)]
    out = state.libero_state(full)
    assert out.shape == (8,) and out.dtype == np.float32
    np.testing.assert_allclose(out[:3], full[:3])
    np.testing.assert_allclose(out[3:6], [0, 0, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(out[6:], full[7:9])
    with pytest.raises(ValueError, match="16 entries"):
        state.libero_state(np.zeros(8))


# --- OpenVLA ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("openvla", "libero"), [(1.0, -1.0), (0.9, -1.0), (0.6, -1.0), (0.4, 1.0), (0.0, 1.0), (0.5, 0.0)]
)
def test_gripper_mapping_is_normalize_then_invert(openvla, libero):
    action = np.array([0.1, -0.2, 0.3, 0.0, 0.01, -0.02, openvla])
    out = state.openvla_to_libero(action)
    # robot_utils: 2 * (g - 0) / (1 - 0) - 1, np.sign, then * -1
    assert out[-1] == -np.sign(2 * openvla - 1) == libero
    np.testing.assert_array_equal(out[:6], action[:6])
    assert action[-1] == openvla  # the input is not changed in place


def test_libero_to_openvla_gripper_round_trips():
    for g in (-1.0, 1.0):
        assert state.openvla_to_libero(np.r_[np.zeros(6), state.libero_to_openvla_gripper(g)])[-1] == g


def test_jpeg_round_trip_matches_libjpeg_at_quality_95():
    import cv2

    image = _image()
    ours = images.jpeg_round_trip(image)
    ok, encoded = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    reference = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]
    assert ok and ours.shape == image.shape and ours.dtype == np.uint8
    assert not np.array_equal(ours, image)  # compression artefacts are the point
    assert np.abs(ours.astype(int) - reference.astype(int)).mean() < 0.5


def _lanczos3(x: float) -> float:
    x = abs(x)
    if x >= 3.0:
        return 0.0
    if x < 1e-8:
        return 1.0
    return 3.0 * math.sin(math.pi * x) * math.sin(math.pi * x / 3.0) / (math.pi * math.pi * x * x)


def _tf_weights(in_size: int, out_size: int) -> np.ndarray:
    """scale_and_translate_op.cc ComputeSpansCore for lanczos3, antialias=True, no translation."""
    inv_scale = in_size / out_size
    kernel_scale = max(inv_scale, 1.0)
    weights = np.zeros((out_size, in_size))
    for x in range(out_size):
        sample = (x + 0.5) * inv_scale
        start = min(max(math.ceil(sample - 3.0 * kernel_scale - 0.5), 0), in_size - 1)
        end = min(max(math.floor(sample + 3.0 * kernel_scale - 0.5), 0), in_size - 1) + 1
        for source in range(start, end):
            weights[x, source] = _lanczos3((source + 0.5 - sample) / kernel_scale)
        weights[x] /= weights[x].sum()
    return weights


def test_lanczos_resize_matches_tensorflow_lanczos3_antialias():
    image = _image()
    wy, wx = _tf_weights(256, 224), _tf_weights(256, 224)
    reference = np.stack([wy @ image[..., c].astype(np.float64) @ wx.T for c in range(3)], axis=-1)
    reference = np.clip(np.round(reference), 0, 255)  # OpenVLA's resize_image: tf.round, clip, cast
    ours = images.resize_lanczos(image, 224, 224)
    diff = np.abs(ours.astype(int) - reference)
    assert ours.shape == (224, 224, 3)
    assert diff.max() <= 2 and diff.mean() < 0.3, (diff.max(), diff.mean())


def _tf_crop_and_resize(image: np.ndarray, box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """crop_and_resize_op.cc, bilinear, one box, float image in [0, 1], pixel by pixel."""
    y1, x1, y2, x2 = box
    height, width = image.shape[:2]
    out = np.zeros((size, size, 3))
    for y in range(size):
        in_y = y1 * (height - 1) + y * (y2 - y1) * (height - 1) / (size - 1)
        top, bottom = math.floor(in_y), math.ceil(in_y)
        y_lerp = in_y - top
        for x in range(size):
            in_x = x1 * (width - 1) + x * (x2 - x1) * (width - 1) / (size - 1)
            left, right = math.floor(in_x), math.ceil(in_x)
            x_lerp = in_x - left
            top_row = image[top, left] + (image[top, right] - image[top, left]) * x_lerp
            bottom_row = image[bottom, left] + (image[bottom, right] - image[bottom, left]) * x_lerp
            out[y, x] = top_row + (bottom_row - top_row) * y_lerp
    return out


def test_center_crop_matches_tensorflow_crop_and_resize():
    image = _image(40, 40)
    side = math.sqrt(0.9)  # 0.9 of the AREA, as OpenVLA's evaluator notes
    offset = (1 - side) / 2
    expected = _tf_crop_and_resize(image / 255.0, (offset, offset, offset + side, offset + side), 40)
    expected = np.clip(np.clip(expected, 0, 1) * 255.5, 0, 255).astype(np.uint8)  # convert_image_dtype saturate
    ours = images.center_crop(image, 0.9)
    assert np.abs(ours.astype(int) - expected.astype(int)).max() <= 1
    np.testing.assert_array_equal(images.center_crop(np.full((30, 30, 3), 77, np.uint8)), 77)


def test_openvla_image_pipeline_and_rotation():
    image = _image()
    out = images.openvla_image(image)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    no_crop = images.openvla_image(image, crop=False)
    np.testing.assert_array_equal(no_crop, images.resize_lanczos(images.jpeg_round_trip(image), 224, 224))
    np.testing.assert_array_equal(images.rotate_180(image), image[::-1, ::-1])
    np.testing.assert_array_equal(images.rotate_180(images.rotate_180(image)), image)
    with pytest.raises(ValueError, match="uint8"):
        images.resize_with_pad(image.astype(np.float32), 224, 224)
