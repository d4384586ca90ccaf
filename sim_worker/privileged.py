"""Privileged simulator state for state-based experts (the `scripted` backend).

`privileged_state(env)` reads the raw LIBERO env (`OffScreenRenderEnv(...).env`, a
`BDDLBaseDomain`) and returns float32 arrays keyed by name. The simulation worker calls it
every step and puts the result into `Observation.privileged`; a visuomotor policy never
sees it.

Keys (all float32, world frame, metres / radians; quaternions are (x, y, z, w) like the
rest of the observation):

- `"<object>/pos"` [3]: body position of every object and fixture of the task
  (`env.objects_dict` and `env.fixtures_dict`), e.g. `"akita_black_bowl_1/pos"`.
- `"<object>/quat"` [4]: body orientation, xyzw.
- `"<object>/bbox"` [6]: (min xyz, max xyz) of the object's collision geoms in its own body
  frame, measured once per env; the expert derives grasp points and heights from it.
- `"<object>/joints"` [n]: positions of the non-free joints of articulated objects and
  fixtures (drawer slides, door and knob hinges), in the order `env.get_object(name).joints`
  lists them; absent for rigid objects.
- `"robot0_base/pos"` [3]: the robot's base (constant); grasp choices avoid folding the
  arm onto it.
- `"<site>/pos"` [3], `"<site>/quat"` [4], `"<site>/size"` [3]: every region site of the
  task (`env.object_sites_dict`: placement regions, `basket_1_contain_region`,
  `flat_stove_1_cook_region`, drawer regions ...); size is the half-extent LIBERO's `In`/`On`
  checks use.

Cost: ids, joint addresses and the constant arrays are computed once per MjSim and cached
on the env object; a call is then a few fancy-indexed reads (about 0.05 ms for a LIBERO
scene). The cache is rebuilt when LIBERO replaces the MjSim (hard reset).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

_CACHE_ATTRIBUTE = "_agentic_exec_privileged_index"


@dataclass
class _Index:
    """Everything about one MjSim that does not change from step to step."""

    sim: object
    body_ids: np.ndarray
    body_pos_keys: list[str]
    body_quat_keys: list[str]
    site_names: list[str]
    site_ids: np.ndarray
    site_pos_keys: list[str]
    site_quat_keys: list[str]
    #: "<name>/joints" -> qpos addresses of its non-free joints.
    joint_addresses: dict[str, np.ndarray]
    #: constant entries (bboxes, site sizes), copied into every result.
    constants: dict[str, np.ndarray]


def privileged_state(env) -> dict[str, np.ndarray]:
    """The privileged state of a LIBERO env as documented in the module docstring.

    `env` is the raw `BDDLBaseDomain` (not the OffScreenRenderEnv wrapper). The returned
    arrays are fresh copies, safe to keep after the next step.
    """
    index = getattr(env, _CACHE_ATTRIBUTE, None)
    if index is None or index.sim is not env.sim:
        index = _build_index(env)
        setattr(env, _CACHE_ATTRIBUTE, index)
    data = env.sim.data._data
    out: dict[str, np.ndarray] = dict(index.constants)

    body_pos = data.xpos[index.body_ids].astype(np.float32)
    # MuJoCo stores wxyz; roll to xyzw to match robosuite's observation convention.
    body_quat = data.xquat[index.body_ids][:, [1, 2, 3, 0]].astype(np.float32)
    out.update(zip(index.body_pos_keys, body_pos, strict=True))
    out.update(zip(index.body_quat_keys, body_quat, strict=True))

    if index.site_names:
        out.update(zip(index.site_pos_keys, data.site_xpos[index.site_ids].astype(np.float32), strict=True))
        site_quat = _mat_to_quat_xyzw(data.site_xmat[index.site_ids].reshape(-1, 3, 3)).astype(np.float32)
        out.update(zip(index.site_quat_keys, site_quat, strict=True))

    for key, addresses in index.joint_addresses.items():
        out[key] = data.qpos[addresses].astype(np.float32)
    return out


def _mat_to_quat_xyzw(mats: np.ndarray) -> np.ndarray:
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
    for row in np.flatnonzero(w < 0.1):
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, m[row].reshape(9))
        out[row] = wxyz[[1, 2, 3, 0]] * (1.0 if wxyz[0] >= 0 else -1.0)
    return out


def _build_index(env) -> _Index:
    model = env.sim.model._model
    data = env.sim.data._data
    body_names = [*env.objects_dict, *env.fixtures_dict]
    body_ids = np.array([env.obj_body_id[name] for name in body_names], dtype=np.int64)
    constants: dict[str, np.ndarray] = {}
    for name, body_id in zip(body_names, body_ids, strict=True):
        constants[f"{name}/bbox"] = _body_frame_bbox(model, data, int(body_id))

    base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot0_base")
    if base_id >= 0:
        constants["robot0_base/pos"] = data.xpos[base_id].astype(np.float32)

    site_names, site_ids = [], []
    for name, site_object in getattr(env, "object_sites_dict", {}).items():
        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        if site_id < 0:
            continue
        site_names.append(name)
        site_ids.append(site_id)
        size = getattr(site_object, "size", None)
        size = model.site_size[site_id] if size is None else size
        constants[f"{name}/size"] = np.asarray(size, dtype=np.float32).reshape(3)

    joint_addresses: dict[str, np.ndarray] = {}
    for name in body_names:
        addresses = []
        for joint in getattr(env.get_object(name), "joints", []) or []:
            joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            if joint_id < 0 or model.jnt_type[joint_id] == mujoco.mjtJoint.mjJNT_FREE:
                continue
            addresses.append(model.jnt_qposadr[joint_id])
        if addresses:
            joint_addresses[f"{name}/joints"] = np.array(addresses, dtype=np.int64)

    for value in constants.values():
        value.setflags(write=False)
    return _Index(
        sim=env.sim,
        body_ids=body_ids,
        body_pos_keys=[f"{name}/pos" for name in body_names],
        body_quat_keys=[f"{name}/quat" for name in body_names],
        site_names=site_names,
        site_ids=np.array(site_ids, dtype=np.int64),
        site_pos_keys=[f"{name}/pos" for name in site_names],
        site_quat_keys=[f"{name}/quat" for name in site_names],
        joint_addresses=joint_addresses,
        constants=constants,
    )


def _body_frame_bbox(model, data, root_id: int) -> np.ndarray:
    """(min xyz, max xyz) of the collision geoms under body `root_id`, in its frame.

    Uses the current pose of the subtree, so articulated fixtures are measured as they
    stand when the index is built (their moving parts are reported by `/joints`).
    """
    in_subtree = np.zeros(model.nbody, dtype=bool)
    in_subtree[root_id] = True
    for body in range(root_id + 1, model.nbody):  # MuJoCo orders parents before children
        in_subtree[body] = in_subtree[model.body_parentid[body]]
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    geoms = np.flatnonzero(in_subtree[model.geom_bodyid] & collides)
    if geoms.size == 0:
        return np.zeros(6, dtype=np.float32)
    root_pos = data.xpos[root_id]
    root_rot = data.xmat[root_id].reshape(3, 3)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    corners = []
    for geom in geoms:
        center, half = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
        local = center + signs * half  # 8 corners in the geom frame
        world = data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T
        corners.append((world - root_pos) @ root_rot)  # into the body frame
    corners = np.concatenate(corners)
    return np.concatenate([corners.min(axis=0), corners.max(axis=0)]).astype(np.float32)


#: Keys of `privileged_state` that change during an episode (poses and joints), not constants.
_DYNAMIC_SUFFIXES = ("/pos", "/quat", "/joints")


def critic_vector(privileged: dict[str, np.ndarray], contact: bool) -> np.ndarray:
    """The asymmetric critic's extra input: every object's pose and articulated-joint positions
    in sorted key order, then the contact flag; float32. Constant entries (bounding boxes, site
    sizes, the robot base) carry no information about progress and are left out. The size is
    fixed per task (the same objects every episode); the deployed actor never sees it."""
    keys = sorted(k for k in privileged if k.endswith(_DYNAMIC_SUFFIXES) and not k.startswith("robot0_base"))
    parts = [np.asarray(privileged[k], dtype=np.float32).reshape(-1) for k in keys]
    parts.append(np.array([1.0 if contact else 0.0], dtype=np.float32))
    return np.concatenate(parts)
