"""Rotations, in one place: quaternions are (x, y, z, w) as robosuite reports them and as the
observation, the step records and the privileged state carry them; matrices rotate column
vectors (world = R @ body).

Each function keeps the exact arithmetic of the copy it replaced (the scripted expert, the
rollback servo, the adapters and the privileged state read), so results stay bit-identical; they
are different conventions, not one formula written twice:

- `quat2axisangle` is robosuite's, as openpi's and LeRobot's LIBERO policies were trained on it
  (no short way round: angles in [0, 2 pi]); `rotation_error` takes the short way, for a servo.
- `rotation_vector` reads a rotation matrix, `rotation_error` a pair of quaternions.

Pure numpy; `mats_to_quats_xyzw` imports MuJoCo only for rows near a half turn.
"""

from __future__ import annotations

import math

import numpy as np


def quat_to_mat(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / max(np.linalg.norm(quat_xyzw), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def mats_to_quats_xyzw(mats: np.ndarray) -> np.ndarray:
    """Rotation matrices [n, 3, 3] -> unit quaternions [n, 4] (x, y, z, w), w >= 0."""
    m = mats
    w = np.sqrt(np.maximum(0.0, 1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2])) / 2
    x = np.sqrt(np.maximum(0.0, 1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2])) / 2
    x = np.copysign(x, m[:, 2, 1] - m[:, 1, 2])
    y = np.copysign(y, m[:, 0, 2] - m[:, 2, 0])
    z = np.copysign(z, m[:, 1, 0] - m[:, 0, 1])
    out = np.stack([x, y, z, w], axis=1)
    # Near half turns the signs above are ill-conditioned: let MuJoCo do those rows.
    rows = np.flatnonzero(w < 0.1)
    if rows.size:
        import mujoco

        for row in rows:
            wxyz = np.empty(4)
            mujoco.mju_mat2Quat(wxyz, m[row].reshape(9))
            out[row] = wxyz[[1, 2, 3, 0]] * (1.0 if wxyz[0] >= 0 else -1.0)
    return out


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def rotation_error(current_quat, target_quat) -> np.ndarray:
    """World-frame axis-angle vector r (|r| in [0, pi]) with R(r) R_current = R_target."""
    cur = np.asarray(current_quat, dtype=float)
    tgt = np.asarray(target_quat, dtype=float)
    cur, tgt = cur / np.linalg.norm(cur), tgt / np.linalg.norm(tgt)
    err = quat_mul(tgt, cur * np.array([-1.0, -1.0, -1.0, 1.0]))
    if err[3] < 0:  # q and -q are the same rotation; take the short way round
        err = -err
    vec_norm = float(np.linalg.norm(err[:3]))
    if vec_norm < 1e-12:
        return np.zeros(3)
    return err[:3] / vec_norm * (2.0 * math.atan2(vec_norm, err[3]))


def quat2axisangle(quat_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's `transform_utils.quat2axisangle`: (x, y, z, w) -> axis * angle (rad), float64.

    w is clipped to [-1, 1]; a (near) zero rotation gives zeros. Like the original, it does not
    flip w < 0 to the short way round, so the angle lies in [0, 2 pi]."""
    quat = np.array(quat_xyzw, dtype=np.float64)
    if quat.shape != (4,):
        raise ValueError(f"quaternion must have 4 entries (x, y, z, w), got shape {quat.shape}")
    quat[3] = min(1.0, max(-1.0, quat[3]))
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def yaw_rotation(yaw: float) -> np.ndarray:
    """Rotation matrix of a turn by `yaw` (rad) about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_rotation(vector: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis times angle), by Rodrigues' formula."""
    angle = float(np.linalg.norm(vector))
    if angle < 1e-9:
        return np.eye(3)
    k = np.asarray(vector, dtype=float) / angle
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def rotation_vector(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (angle in [0, pi])."""
    cos_angle = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos_angle))
    if angle < 1e-6:
        return np.zeros(3)
    if np.pi - angle < 1e-3:  # near a half turn: the axis is the dominant column of (R + I) / 2
        sym = (rot + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle
