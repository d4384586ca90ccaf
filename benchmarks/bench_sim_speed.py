"""Control steps per second of a state-only LIBERO env: robosuite's stock step vs. the speed-ups
(`sim_worker/speedups.py`), and the MuJoCo floor measured in the same run.

Both envs run the same random actions from the same initial states (numpy's global RNG, which
LIBERO uses to place fixtures, seeded alike), arm after arm in alternating rounds so machine noise
hits all arms alike; only `env.step` is timed. The floor is the simulation work no Python
controller can avoid, on the states the stock episodes visit: per control step, restore the state
the stock env had before that step (with the torques it applied) and run, per sub-step, one
`mj_forward`, one `mj_fullM` (the controller's dense mass matrix) and one `mj_step`. The speed-ups
skip part of that (see the module), so their step can be under the floor. Also checks that the
stock and fast episodes end in bit-identical qpos. Prints figures and ratios; asserts nothing.

    python benchmarks/bench_sim_speed.py --episodes 3 --steps 100 --rounds 3
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import mujoco
import numpy as np

from sim_worker import speedups
from sim_worker.env import LiberoEnv, LiberoEnvConfig

#: What one floor snapshot restores (qpos, qvel, act, warm start, time, ctrl, ...).
STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_CTRL


def run_env(env: LiberoEnv, init_state: int, actions: np.ndarray, snapshots: list | None = None):
    """Steps `actions` from `init_state`; returns (seconds spent in env.step, final qpos)."""
    np.random.seed(init_state)
    env.reset(options={"init_state": init_state})
    model, data = env.raw.sim.model._model, env.raw.sim.data._data
    size = mujoco.mj_stateSize(model, STATE_SPEC)
    busy = 0.0
    for action in actions:
        if snapshots is not None:
            before = np.empty(size)
            mujoco.mj_getState(model, data, before, STATE_SPEC)
        t0 = time.perf_counter()
        env.step(action)
        busy += time.perf_counter() - t0
        if snapshots is not None:
            # The state before the step, with the torques the controller applied during it.
            ctrl = data.ctrl.copy()
            snapshots.append((before, ctrl))
    return busy, data.qpos.copy()


def run_floor(model, data, snapshots, substeps: int) -> float:
    """Seconds for the floor's work over the recorded control steps."""
    size = mujoco.mj_stateSize(model, STATE_SPEC)
    busy = 0.0
    for before, ctrl in snapshots:
        assert before.shape == (size,)
        t0 = time.perf_counter()
        mujoco.mj_setState(model, data, before, STATE_SPEC)
        data.ctrl[:] = ctrl
        for _ in range(substeps):
            mujoco.mj_forward(model, data)
            mass_matrix = np.ndarray(shape=(model.nv, model.nv), dtype=np.float64, order="C")
            mujoco.mj_fullM(model, data, mass_matrix)
            mujoco.mj_step(model, data)
        busy += time.perf_counter() - t0
    return busy


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=3, help="initial states per arm and round")
    parser.add_argument("--steps", type=int, default=100, help="control steps per episode")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the arms")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random actions")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    stock = LiberoEnv(LiberoEnvConfig(args.suite, args.task, speedups=False))
    fast = LiberoEnv(LiberoEnvConfig(args.suite, args.task, speedups=True))
    if not fast.speedups_active:
        print(f"warning: the speed-ups are not active ({speedups.ENV_VAR} or versions); both arms run stock code")
    rng = np.random.default_rng(args.seed)
    actions = rng.uniform(-1.0, 1.0, size=(args.episodes, args.steps, 7))
    episodes = range(args.episodes)

    # Warm-up (numba JIT, first-call costs) and the floor's snapshots from the stock episodes.
    snapshots: list = []
    for e in episodes:
        run_env(stock, e, actions[e], snapshots)
        run_env(fast, e, actions[e])
    model = stock.raw.sim.model._model
    floor_data = mujoco.MjData(model)
    raw = stock.raw
    substeps = int(raw.control_timestep / raw.model_timestep)
    run_floor(model, floor_data, snapshots[:5], substeps)

    arms = ("stock robosuite", "speed-ups", "MuJoCo floor")
    busy = dict.fromkeys(arms, 0.0)
    identical = True
    for _ in range(args.rounds):
        final = []
        for e in episodes:
            seconds, qpos = run_env(stock, e, actions[e])
            busy["stock robosuite"] += seconds
            final.append(qpos)
        for e in episodes:
            seconds, qpos = run_env(fast, e, actions[e])
            busy["speed-ups"] += seconds
            identical &= bool(np.array_equal(final[e], qpos))
        busy["MuJoCo floor"] += run_floor(model, floor_data, snapshots, substeps)
    stock.close()
    fast.close()

    steps = args.rounds * args.episodes * args.steps
    rate = {arm: steps / seconds for arm, seconds in busy.items()}
    print(
        f"\nstate-only LIBERO control step ({substeps} sub-steps), {args.suite} task {args.task}: "
        f"{args.rounds} rounds x {args.episodes} episodes x {args.steps} steps per arm"
    )
    print(f"{'arm':<18}{'steps':>7}{'seconds':>9}{'steps/s':>9}{'ms/step':>9}")
    for arm in arms:
        print(f"{arm:<18}{steps:>7}{busy[arm]:>9.2f}{rate[arm]:>9.1f}{1e3 * busy[arm] / steps:>9.2f}")
    print(f"speed-ups / stock steps/s: {rate['speed-ups'] / rate['stock robosuite']:.2f}x (target >= 1.5x)")
    print(f"stock step / floor: {busy['stock robosuite'] / busy['MuJoCo floor']:.2f}x the floor's time")
    print(f"speed-ups step / floor: {busy['speed-ups'] / busy['MuJoCo floor']:.2f}x the floor's time")
    print(f"final qpos of stock and speed-ups episodes bit-identical: {'yes' if identical else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
