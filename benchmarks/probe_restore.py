"""What does a frozen policy need back after a push? A restore probe for any backend.

Every episode is run once per variant from the same initial state, with the same policy seed and
the same push (the disturbance setting's: 5 steps of U(-3, 3) actions at a step drawn from the
first half of the budget). The variants differ in what the push does and in what is put back
when it ends, after which the frozen policy is restarted (`Reset` with attempt 1's seed, as every
rollback does), so the differences are paired:

    standard         no push
    push             the push as the disturbance setting has it (all 7 action dimensions)
    push-arm         the push on the 6 arm dimensions; the gripper keeps the policy's command
    push-gripper     the push on the gripper dimension only
    full             push; then the whole MuJoCo state (qpos, qvel, act, warm start, ctrl, time)
                     and the gripper's integrated command as they were just before it
    arm              push; then the 7 arm joints (qpos, qvel) only
    arm+fingers      push; then the arm joints, the finger joints and the gripper's command
    all-but-fingers  push; then everything except the finger joints
    objects          push; then only the objects and fixtures (the arm left where the push put it)
    servo            push; then the rollback servo (the one RETRY/REPAIR use, no teleporting)
                     drives the end-effector back to its pose just before the push, the gripper
                     commanded as the policy last commanded it
    servo-open       the same servo with the gripper held open, as RETRY/REPAIR do today

Only the two servo variants are something a real robot can do; the teleporting ones say what a rollback
would have to give back for the policy to work again. Each push is classified from the
`push` variant's own simulation at its end: how far each object moved (position), how far it
tilted (angle between its orientations), and whether the robot touched anything but the table
during it. "In the air": no object moved 5 mm or tilted 5 degrees; otherwise "into the scene".
"Tipped": an object tilted 30 degrees or more.

Before the episodes, `check_full_restore` verifies on the first episode that the full restore
is exact: the restored arrays equal the snapshot, and 30 steps of the same actions from the
restored state give bit-identical states to 30 steps from the original.

    python benchmarks/probe_restore.py --backend diffusion --option checkpoint=policies/spatial0 --option threads=1 \
        --suite libero_spatial --task 0 --episodes 20 --out docs/results/data/restore_probe_spatial0.json

Prints a table per push class; with --out writes every episode's row (JSON) and the table
(Markdown beside it). Asserts nothing about success: it measures.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agentic_exec.contract import Pose
from agentic_exec.policy import PolicyBackend
from agentic_exec.suites import init_state_of
from experiments.evaluation import paired_difference
from services.action_server.backend import create_backend
from services.action_server.cli import parse_options
from sim_worker.action_queue import ActionQueue
from sim_worker.disturbance import DisturbanceConfig, DisturbanceSchedule
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, attempt_seed, episode_seed
from sim_worker.rollback import Rollback, RollbackConfig

VARIANTS = (
    "standard",
    "push",
    "push-arm",
    "push-gripper",
    "full",
    "arm",
    "arm+fingers",
    "all-but-fingers",
    "objects",
    "servo",
    "servo-open",
)
RESTORES = {"full", "arm", "arm+fingers", "all-but-fingers", "objects"}
MOVED_M, TILTED_DEG, TIPPED_DEG = 0.005, 5.0, 30.0


@dataclass
class Snapshot:
    """Everything of MuJoCo's data that a step reads, and the gripper's integrated command."""

    arrays: dict[str, np.ndarray]
    gripper_action: np.ndarray | None
    objects: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


_DATA_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "ctrl", "time", "mocap_pos", "mocap_quat")


def _data(env: LiberoEnv):
    return env.raw.sim.data._data


def _robot(env: LiberoEnv):
    return env.raw.robots[0]


def object_poses(env: LiberoEnv) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World position and rotation matrix of every movable object of the task."""
    data, model = _data(env), env.raw.sim.model
    poses = {}
    for name in env.raw.objects_dict:
        body = model.body_name2id(env.raw.objects_dict[name].root_body)
        poses[name] = (np.array(data.xpos[body]), np.array(data.xmat[body]).reshape(3, 3))
    return poses


def snapshot(env: LiberoEnv) -> Snapshot:
    data = _data(env)
    gripper = getattr(_robot(env), "gripper", None)
    command = getattr(gripper, "current_action", None)
    return Snapshot(
        {name: np.array(getattr(data, name)) for name in _DATA_FIELDS},
        None if command is None else np.array(command),
        object_poses(env),
    )


def _indices(env: LiberoEnv) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """qpos and qvel indices of the arm, the fingers and everything else (objects, fixtures)."""
    robot = _robot(env)
    arm = (np.asarray(robot._ref_joint_pos_indexes), np.asarray(robot._ref_joint_vel_indexes))
    fingers = (np.asarray(robot._ref_gripper_joint_pos_indexes), np.asarray(robot._ref_gripper_joint_vel_indexes))
    data = _data(env)
    rest_pos = np.setdiff1d(np.arange(data.qpos.size), np.concatenate([arm[0], fingers[0]]))
    rest_vel = np.setdiff1d(np.arange(data.qvel.size), np.concatenate([arm[1], fingers[1]]))
    return {"arm": arm, "fingers": fingers, "objects": (rest_pos, rest_vel)}


def restore(env: LiberoEnv, snap: Snapshot, what: str) -> None:
    """Put back part or all of `snap` and recompute what depends on it (mj_forward)."""
    import mujoco

    data = _data(env)
    if what == "full":
        for name, value in snap.arrays.items():
            if name == "time":
                data.time = float(value)
            else:
                getattr(data, name)[...] = value
        parts, gripper_command = (), True
    else:
        parts = {
            "arm": ("arm",),
            "arm+fingers": ("arm", "fingers"),
            "all-but-fingers": ("arm", "objects"),
            "objects": ("objects",),
        }[what]
        gripper_command = "fingers" in parts
    index = _indices(env)
    for part in parts:
        pos, vel = index[part]
        data.qpos[pos] = snap.arrays["qpos"][pos]
        data.qvel[vel] = snap.arrays["qvel"][vel]
    gripper = getattr(_robot(env), "gripper", None)
    if gripper_command and gripper is not None and snap.gripper_action is not None:
        gripper.current_action = np.array(snap.gripper_action)
    mujoco.mj_forward(env.raw.sim.model._model, data)
    # The observation the policy sees next must be of the restored state.
    env._raw_obs = env.raw._get_observations(force_update=True)


def check_full_restore(env: LiberoEnv, spec: EpisodeSpec, steps: int = 30) -> list[str]:
    """Problems with the full restore (empty: exact). Snapshot after 20 steps, run `steps`
    seeded random actions, restore, run the same actions again, compare every step's arrays."""
    env.reset(seed=spec.seed, options={"init_state": spec.init_state, "episode_id": spec.episode_id})
    rng = np.random.default_rng(spec.seed)
    for _ in range(20):
        env.step(rng.uniform(-0.3, 0.3, 7))
    snap = snapshot(env)
    actions = rng.uniform(-1, 1, (steps, 7))

    def run() -> list[dict[str, np.ndarray]]:
        out = []
        for a in actions:
            env.step(a)
            out.append({n: np.array(getattr(_data(env), n)) for n in _DATA_FIELDS})
        return out

    first = run()
    restore(env, snap, "full")
    problems = [
        f"{n} differs right after the restore"
        for n, v in snap.arrays.items()
        if not np.array_equal(getattr(_data(env), n), v)
    ]
    second = run()
    for t, (a, b) in enumerate(zip(first, second, strict=True)):
        problems += [f"{n} differs {t + 1} steps after the restore" for n in a if not np.array_equal(a[n], b[n])]
        if problems:
            break
    return problems


def _tilt_deg(before: np.ndarray, after: np.ndarray) -> float:
    cos = (np.trace(before.T @ after) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def push_effect(before: dict, after: dict) -> dict:
    moved = {n: float(np.linalg.norm(after[n][0] - before[n][0])) for n in before}
    tilted = {n: _tilt_deg(before[n][1], after[n][1]) for n in before}
    worst = max(moved, key=moved.get)
    return {
        "max_moved_m": round(moved[worst], 4),
        "most_moved": worst,
        "max_tilt_deg": round(max(tilted.values()), 1),
        "scene": bool(max(moved.values()) >= MOVED_M or max(tilted.values()) >= TILTED_DEG),
        "tipped": bool(max(tilted.values()) >= TIPPED_DEG),
    }


def run_variant(env: LiberoEnv, policy: PolicyBackend, spec: EpisodeSpec, variant: str) -> dict:
    """One episode of one variant; returns its row (success, steps, and for `push` the push's effect)."""
    obs, _ = env.reset(seed=spec.seed, options={"init_state": spec.init_state, "episode_id": spec.episode_id})
    policy.reset(spec.episode_id, spec.task_id, attempt_seed(spec.seed, 0))
    cfg = DisturbanceConfig(enabled=variant != "standard")
    schedule = DisturbanceSchedule(cfg, env.max_steps, spec.seed)
    queue = ActionQueue(policy)
    snap: Snapshot | None = None
    servo: Rollback | None = None
    last_gripper = -1.0
    row: dict = {"variant": variant, "push_at": schedule.start}
    end_of_push = None if schedule.start is None else schedule.start + cfg.duration
    while True:
        t = env.step_count
        if t == schedule.start:
            snap, snap_pose = snapshot(env), Pose.from_state(obs.state)
        if t == end_of_push and snap is not None:
            if variant == "push":
                row.update(push_effect(snap.objects, object_poses(env)))
            if variant in RESTORES:
                restore(env, snap, variant)
                obs = env._observation(env._raw_obs)
            if variant in RESTORES or variant.startswith("servo"):
                queue.drop()
                policy.reset(spec.episode_id, spec.task_id, attempt_seed(spec.seed, 1))
            if variant.startswith("servo"):
                gripper = last_gripper if variant == "servo" else RollbackConfig().gripper
                servo = Rollback(snap_pose, RollbackConfig(gripper=gripper))
        action = servo.next_action(Pose.from_state(obs.state)) if servo is not None else None
        if action is None:
            if servo is not None:
                row.update(servo=servo.outcome, servo_steps=servo.steps)
                servo = None
            action = queue.next(obs)
            if not schedule.active(t):
                last_gripper = float(action[6])
        executed, pushed = schedule.apply(t, action)
        if pushed and variant == "push-arm":
            executed = np.append(executed[:6], action[6]).astype(np.float32)
        elif pushed and variant == "push-gripper":
            executed = np.append(action[:6], executed[6]).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            row.update(success=bool(info["success"]), steps=env.step_count)
            return row


def table(episodes: list[dict], variants: list[str], title: str) -> str:
    """One Markdown table: success per variant over all pushes, in the air, into the scene."""
    classes = {"all": episodes}
    if "push" in variants:
        # An episode that succeeded before its push ended was never pushed: it has no class.
        classes["in the air"] = [e for e in episodes if e["push"].get("scene") is False]
        classes["into the scene"] = [e for e in episodes if e["push"].get("scene") is True]
        classes["done before the push"] = [e for e in episodes if "scene" not in e["push"]]
    head = "| variant | " + " | ".join(f"{c} ({len(v)})" for c, v in classes.items()) + " |"
    lines = [f"### {title}", "", head, "|---|" + "---|" * len(classes)]
    for variant in variants:
        cells = []
        for subset in classes.values():
            rows = [e[variant] for e in subset]
            wins = sum(r["success"] for r in rows)
            cell = f"{wins}/{len(rows)}"
            if variant != "push" and "push" in variants and rows:
                mean, lo, hi = paired_difference([r["success"] for r in rows], [e["push"]["success"] for e in subset])
                cell += f" ({mean * 100:+.0f} [{lo * 100:+.0f}, {hi * 100:+.0f}] vs push)"
            cells.append(cell)
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    if "push" in variants:
        scene = [e["push"] for e in episodes if e["push"].get("scene")]
        tipped = sum(p["tipped"] for p in scene)
        moved = sorted(p["max_moved_m"] * 100 for p in scene)
        lines += [
            "",
            f"Pushes into the scene: {len(scene)}; an object tipped (>= {TIPPED_DEG:.0f} deg) in {tipped};"
            f" largest object displacement per push (cm): {', '.join(f'{m:.1f}' for m in moved) or '-'}.",
        ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="scripted")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of the variants")
    parser.add_argument("--out", type=Path, help="JSON file of every episode's rows (a .md table is written beside it)")
    parser.add_argument("--table", action="store_true", help="only write the table again from --out's JSON")
    args = parser.parse_args()
    if args.table:
        if args.out is None or not args.out.is_file():
            parser.error("--table needs --out naming a probe's JSON file")
        payload = json.loads(args.out.read_text())
        text = table(payload["episodes"], payload["variants"], payload["title"])
        text += f"\n\nFull restore: {payload['full_restore']}.\n"
        args.out.with_suffix(".md").write_text(text)
        print(text)
        return 0
    logging.basicConfig(level=logging.WARNING)
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")

    backend = create_backend(args.backend, **parse_options(args.option))
    meta = backend.metadata()
    env = LiberoEnv(LiberoEnvConfig.for_policy(meta, args.suite, args.task))
    spec0 = EpisodeSpec(args.suite, args.task, 0, episode_seed(args.seed, args.suite, args.task, 0))
    problems = check_full_restore(env, spec0)
    exact = "exact" if not problems else "NOT exact: " + "; ".join(problems[:3])
    print(f"full restore check (30 steps after a snapshot, bit for bit): {exact}", flush=True)
    # Finished episodes are kept beside --out, so a stopped probe continues where it stopped.
    partial = args.out.with_suffix(".partial.jsonl") if args.out else None
    done = {}
    if partial is not None and partial.exists():
        for line in partial.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill
            if set(variants) <= set(row):
                done[row["episode"]] = row
        print(f"resuming: {len(done)} episodes already probed", flush=True)
    episodes = []
    for e in range(args.episodes):
        if e in done:
            episodes.append(done[e])
            continue
        spec = EpisodeSpec(args.suite, args.task, init_state_of(e), episode_seed(args.seed, args.suite, args.task, e))
        push_at = DisturbanceSchedule(DisturbanceConfig(enabled=True), env.max_steps, spec.seed).start
        rows = {v: run_variant(env, backend, spec, v) for v in variants}
        episodes.append({"episode": e, "init_state": spec.init_state, "seed": spec.seed, "push_at": push_at, **rows})
        if partial is not None:
            partial.parent.mkdir(parents=True, exist_ok=True)
            with partial.open("a") as f:
                f.write(json.dumps(episodes[-1]) + "\n")
        summary = " ".join(f"{v}={'S' if r['success'] else '.'}" for v, r in rows.items())
        where = ""
        if "push" in rows and "scene" in rows["push"]:
            p = rows["push"]
            where = f" [{'scene' if p['scene'] else 'air'}, moved {p['max_moved_m'] * 100:.1f} cm]"
        print(f"episode {e} push at {push_at}{where}: {summary}", flush=True)
    env.close()
    options = " ".join(args.option)
    title = f"{args.backend} {options} on {args.suite} {args.task}, {args.episodes} paired episodes, seed {args.seed}"
    text = table(episodes, variants, title) + f"\n\nFull restore: {exact}.\n"
    print("\n" + text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"title": title, "full_restore": exact, "variants": variants, "episodes": episodes}
        args.out.write_text(json.dumps(payload, indent=1) + "\n")
        args.out.with_suffix(".md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
