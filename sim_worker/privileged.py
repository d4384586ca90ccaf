"""Privileged simulator state for state-based experts (the `scripted` backend).

`privileged_state(env)` reads the raw LIBERO env (`OffScreenRenderEnv(...).env`, a
`BDDLBaseDomain`) and returns float32 arrays keyed by name, packed into one vector
(`agentic_exec.privileged.PackedPrivileged`, a read-only mapping) so it goes on the wire as one
tensor without being gathered. The simulation worker calls it every step and puts the result
into `Observation.privileged`; a visuomotor policy never sees it.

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
- `"<object>/joint_axes"` [n, 3], `"<object>/joint_anchors"` [n, 3]: world axis (unit) and
  anchor point of each of those joints, same order.
- `"<object>/joint_hinge"` [n]: 1 for a hinge (door, knob; radians), 0 for a slide (drawer;
  metres). `"<object>/joint_ranges"` [n, 2]: the joints' (lower, upper) limits.
- `"<object>/joint_parts"` [n, 6]: world axis-aligned box (min xyz, max xyz) of the collision
  geoms each joint moves (the drawer box, the door, the knob).
- `"<object>/joint_handles"` [n, 6]: world box of the handle of that part: the moved collision
  geom whose centre lies farthest out along the slide axis from the object's box centre
  (a drawer's handle bar) or farthest from the hinge axis (a door's handle), chosen once.
- `"<site>/joint_index"` [k]: for region sites that belong to an articulated part (drawer
  regions), the indices into their parent's `/joints` of the joints LIBERO's `Open`/`Close`
  test for that region.
- `"robot0_base/pos"` [3]: the robot's base (constant); grasp choices avoid folding the
  arm onto it.
- `"<site>/pos"` [3], `"<site>/quat"` [4], `"<site>/size"` [3]: every region site of the
  task (`env.object_sites_dict`: placement regions, `basket_1_contain_region`,
  `flat_stove_1_cook_region`, drawer regions ...); size is the half-extent LIBERO's `In`/`On`
  checks use.

Cost: ids, joint addresses, the geoms of each moving part, handle choices and the constant
arrays, and the layout of the packed vector, are computed once per MjSim and cached on the env
object; a call is then a few fancy-indexed reads plus the world boxes of the moving parts,
written into the vector in one concatenation (0.23-0.24 ms for libero_spatial 0 and
libero_goal 0 with a three-drawer cabinet and a stove, against ~6 ms per `env.step`).
The cache is rebuilt when LIBERO replaces the MjSim (hard reset).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from agentic_exec.privileged import PackedPrivileged, PrivilegedLayout
from agentic_exec.rotations import mats_to_quats_xyzw

_CACHE_ATTRIBUTE = "_agentic_exec_privileged_index"


@dataclass
class _Index:
    """Everything about one MjSim that does not change from step to step."""

    sim: object
    model: object
    #: Every entry's name and shape, in the order privileged_state writes them.
    layout: PrivilegedLayout
    #: The constant entries (bboxes, site sizes, ...), flattened: the vector's first part.
    constant_values: np.ndarray
    body_ids: np.ndarray
    site_names: list[str]
    site_ids: np.ndarray
    #: "<name>/joints" -> qpos addresses of its non-free joints.
    joint_addresses: dict[str, np.ndarray]
    #: "<name>" -> joint ids of its non-free joints (same order as its "/joints").
    joint_ids: dict[str, np.ndarray]
    #: "<name>" -> for each of those joints, the collision geoms it moves, and its handle geom.
    part_geoms: dict[str, list[np.ndarray]]
    handle_geoms: dict[str, np.ndarray]


def privileged_state(env) -> PackedPrivileged:
    """The privileged state of a LIBERO env as documented in the module docstring, packed into
    one fresh float32 vector in the index's fixed layout (`agentic_exec.privileged`), so it goes
    on the wire without being gathered entry by entry.

    `env` is the raw `BDDLBaseDomain` (not the OffScreenRenderEnv wrapper). The result is a
    fresh, read-only copy, safe to keep after the next step.
    """
    index = getattr(env, _CACHE_ATTRIBUTE, None)
    if index is None or index.sim is not env.sim:
        index = _build_index(env)
        setattr(env, _CACHE_ATTRIBUTE, index)
    data = env.sim.data._data
    # In the layout's order (_build_index): constants, body poses, site poses, joint entries.
    # MuJoCo stores quaternions wxyz; roll to xyzw to match robosuite's observation convention.
    blocks = [index.constant_values, data.xpos[index.body_ids], data.xquat[index.body_ids][:, [1, 2, 3, 0]]]
    if index.site_names:
        blocks += [data.site_xpos[index.site_ids], mats_to_quats_xyzw(data.site_xmat[index.site_ids].reshape(-1, 3, 3))]
    blocks += [data.qpos[addresses] for addresses in index.joint_addresses.values()]
    for name, joint_ids in index.joint_ids.items():
        blocks += [
            data.xaxis[joint_ids],
            data.xanchor[joint_ids],
            np.stack([_world_box(data, index.model, g) for g in index.part_geoms[name]]),
            np.stack([_world_box(data, index.model, [g]) for g in index.handle_geoms[name]]),
        ]
    return PackedPrivileged(np.concatenate([block.ravel() for block in blocks], dtype=np.float32), index.layout)


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def _geom_corners(data, model, geoms) -> np.ndarray:
    """World corners [8 * len(geoms), 3] of the geoms' local bounding boxes."""
    geoms = np.asarray(geoms, dtype=np.int64)
    aabb = model.geom_aabb[geoms]  # [g, 6]: centre, half-size in the geom frame
    local = aabb[:, None, :3] + _SIGNS[None] * aabb[:, None, 3:]
    rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
    return (data.geom_xpos[geoms][:, None, :] + np.einsum("gkj,gij->gki", local, rot)).reshape(-1, 3)


def _world_box(data, model, geoms) -> np.ndarray:
    if len(geoms) == 0:
        return np.zeros(6, dtype=np.float32)
    corners = _geom_corners(data, model, geoms)
    return np.concatenate([corners.min(axis=0), corners.max(axis=0)]).astype(np.float32)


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
    joint_ids: dict[str, np.ndarray] = {}
    joint_names: dict[str, list[str]] = {}
    part_geoms: dict[str, list[np.ndarray]] = {}
    handle_geoms: dict[str, np.ndarray] = {}
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    for name, body_id in zip(body_names, body_ids, strict=True):
        addresses, ids, names = [], [], []
        for joint in getattr(env.get_object(name), "joints", []) or []:
            joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            if joint_id < 0 or model.jnt_type[joint_id] == mujoco.mjtJoint.mjJNT_FREE:
                continue
            addresses.append(model.jnt_qposadr[joint_id])
            ids.append(joint_id)
            names.append(joint)
        if not addresses:
            continue
        joint_addresses[f"{name}/joints"] = np.array(addresses, dtype=np.int64)
        joint_ids[name] = np.array(ids, dtype=np.int64)
        joint_names[name] = names
        hinge = np.array([model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in ids], dtype=np.float32)
        constants[f"{name}/joint_hinge"] = hinge
        constants[f"{name}/joint_ranges"] = model.jnt_range[ids].astype(np.float32)
        box = constants[f"{name}/bbox"]
        root_rot = data.xmat[body_id].reshape(3, 3)
        root_center = data.xpos[body_id] + root_rot @ ((box[:3] + box[3:]) / 2)
        parts, handles = [], []
        for joint_id, is_hinge in zip(ids, hinge, strict=True):
            geoms = np.flatnonzero(_in_subtree(model, int(model.jnt_bodyid[joint_id]))[model.geom_bodyid] & collides)
            parts.append(geoms)
            if geoms.size == 0:
                handles.append(-1)
                continue
            centres = data.geom_xpos[geoms]
            axis, anchor = data.xaxis[joint_id], data.xanchor[joint_id]
            if is_hinge:  # farthest from the hinge line
                offset = centres - anchor
                reach = np.linalg.norm(offset - np.outer(offset @ axis, axis), axis=1)
            else:  # farthest out of the object along the slide
                reach = np.abs((centres - root_center) @ axis)
            handles.append(int(geoms[int(np.argmax(reach))]))
        part_geoms[name] = parts
        handle_geoms[name] = np.array(handles, dtype=np.int64)

    for site_name in site_names:
        parent = getattr(env.object_sites_dict[site_name], "parent_name", None)
        site_joints = getattr(env.object_sites_dict[site_name], "joints", None) or []
        if parent in joint_names and site_joints:
            positions = [joint_names[parent].index(j) for j in site_joints if j in joint_names[parent]]
            if positions:
                constants[f"{site_name}/joint_index"] = np.array(positions, dtype=np.float32)

    entries = [(key, value.shape) for key, value in constants.items()]
    entries += [(f"{name}/pos", (3,)) for name in body_names] + [(f"{name}/quat", (4,)) for name in body_names]
    entries += [(f"{name}/pos", (3,)) for name in site_names] + [(f"{name}/quat", (4,)) for name in site_names]
    entries += [(key, addresses.shape) for key, addresses in joint_addresses.items()]
    for name, ids in joint_ids.items():
        n = len(ids)
        entries += [(f"{name}/joint_axes", (n, 3)), (f"{name}/joint_anchors", (n, 3))]
        entries += [(f"{name}/joint_parts", (len(part_geoms[name]), 6))]
        entries += [(f"{name}/joint_handles", (len(handle_geoms[name]), 6))]
    values = [np.asarray(v, dtype=np.float32).ravel() for v in constants.values()]
    return _Index(
        sim=env.sim,
        model=model,
        layout=PrivilegedLayout(tuple(entries)),
        constant_values=np.concatenate(values) if values else np.zeros(0, np.float32),
        body_ids=body_ids,
        site_names=site_names,
        site_ids=np.array(site_ids, dtype=np.int64),
        joint_addresses=joint_addresses,
        joint_ids=joint_ids,
        part_geoms=part_geoms,
        handle_geoms=handle_geoms,
    )


def _in_subtree(model, root_id: int) -> np.ndarray:
    """Boolean mask over bodies: `root_id` and its descendants."""
    in_subtree = np.zeros(model.nbody, dtype=bool)
    in_subtree[root_id] = True
    for body in range(root_id + 1, model.nbody):  # MuJoCo orders parents before children
        in_subtree[body] = in_subtree[model.body_parentid[body]]
    return in_subtree


def _body_frame_bbox(model, data, root_id: int) -> np.ndarray:
    """(min xyz, max xyz) of the collision geoms under body `root_id`, in its frame.

    Uses the current pose of the subtree, so articulated fixtures are measured as they
    stand when the index is built (their moving parts are reported by `/joints`).
    """
    in_subtree = _in_subtree(model, root_id)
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
