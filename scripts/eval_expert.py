"""Evaluate the scripted expert in process (no gRPC) on a LIBERO suite.

Runs N episodes per task from the benchmark's fixed initial states (10 no-op settle steps
first, the common step budgets) at a given noise level and prints a per-task success table.

    .venv/bin/python scripts/eval_expert.py --suite libero_spatial --episodes 5 --noise 0
    .venv/bin/python scripts/eval_expert.py --suite libero_object --tasks 0 3 --episodes 2 --trace
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentic_exec.observation import Observation  # noqa: E402
from services.action_server.backend import BackendError  # noqa: E402
from services.backends.scripted.backend import DEFAULT_NOISE, ScriptedBackend  # noqa: E402
from sim_worker.privileged import privileged_state  # noqa: E402

#: Step budgets of the common LIBERO evaluators (SPEC 1.4).
STEP_BUDGETS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
SETTLE_STEPS = 10
SETTLE_ACTION = [0.0] * 6 + [-1.0]


@dataclass
class EpisodeResult:
    task: int
    init_state: int
    success: bool
    steps: int
    wall_s: float
    replans: int = 0
    error: str = ""
    phases: list[str] = field(default_factory=list)


def observation_from_env(obs: dict, env, task_id: str, episode_id: str, step: int, instruction: str) -> Observation:
    """The domain Observation the simulation worker would send, built from a LIBERO obs dict."""
    state = np.concatenate(
        [obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"], obs["robot0_joint_pos"]]
    ).astype(np.float32)
    return Observation(
        state=state,
        instruction=instruction,
        task_id=task_id,
        episode_id=episode_id,
        step=step,
        privileged=privileged_state(env.env),
    )


def make_env(suite_name: str, task_index: int):
    """(env, task, initial states) for one benchmark task, state only (no rendering)."""
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[suite_name]()
    task = suite.get_task(task_index)
    path = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    # hard_reset=False: reset in ~40 ms instead of rebuilding the MjSim (~3 s); the fixed
    # initial state is set right after anyway.
    env = OffScreenRenderEnv(bddl_file_name=path, use_camera_obs=False, has_offscreen_renderer=False, hard_reset=False)
    return env, task, suite.get_task_init_states(task_index)


def run_episode(env, backend, task_id, instruction, init_state, seed, budget, trace=False) -> EpisodeResult:
    """One episode from a fixed initial state; success is LIBERO's `check_success`."""
    start = time.perf_counter()
    env.reset()
    obs = env.set_init_state(init_state)
    for _ in range(SETTLE_STEPS):
        obs, *_ = env.step(SETTLE_ACTION)
    episode_id = f"{task_id}#{seed}"
    backend.reset(episode_id, task_id, seed=seed)
    phases, success, step = [], False, 0
    for step in range(budget):
        observation = observation_from_env(obs, env, task_id, episode_id, step, instruction)
        action = backend.infer(observation)[0]
        if trace:
            state = backend.debug_state(episode_id)
            phase = state["phase"].name if state["phase"] is not None else "-"
            if not phases or phases[-1].split("@")[0] != phase:
                phases.append(f"{phase}@{step}")
        obs, _, done, _ = env.step(action.tolist())
        if env.check_success():
            success = True
            break
    replans = backend.debug_state(episode_id)["replans"]
    return EpisodeResult(0, 0, success, step + 1, time.perf_counter() - start, replans, phases=phases)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial", choices=sorted(STEP_BUDGETS))
    parser.add_argument("--tasks", type=int, nargs="*", help="task indices (default: all 10)")
    parser.add_argument("--episodes", type=int, default=5, help="initial states per task, from --first-init on")
    parser.add_argument("--first-init", type=int, default=0, help="index of the first initial state")
    parser.add_argument("--noise", type=float, default=DEFAULT_NOISE, help="perception noise (m)")
    parser.add_argument("--seed", type=int, default=0, help="added to the init-state index to seed each episode")
    parser.add_argument("--budget", type=int, help="step budget (default: the suite's)")
    parser.add_argument("--trace", action="store_true", help="print each episode's phase sequence")
    parser.add_argument("--json", type=Path, help="also write per-episode results here")
    args = parser.parse_args(argv)

    budget = args.budget or STEP_BUDGETS[args.suite]
    backend = ScriptedBackend(noise=args.noise)
    results: list[EpisodeResult] = []
    for task_index in args.tasks if args.tasks is not None else range(10):
        task_id = f"{args.suite}/{task_index}"
        try:
            backend.reset("probe", task_id)
        except BackendError as error:
            print(f"{task_id}: unsupported: {error}", flush=True)
            continue
        env, task, init_states = make_env(args.suite, task_index)
        for init in range(args.first_init, min(args.first_init + args.episodes, len(init_states))):
            result = run_episode(
                env, backend, task_id, task.language, init_states[init], args.seed + init, budget, args.trace
            )
            result.task, result.init_state = task_index, init
            results.append(result)
            line = f"{task_id} init {init}: {'ok  ' if result.success else 'FAIL'} {result.steps:4d} steps"
            line += f" {result.wall_s:5.1f} s replans {result.replans}"
            print(line + (f"  {' '.join(result.phases)}" if args.trace else ""), flush=True)
        env.close()

    print(f"\n{args.suite}, noise {args.noise:g} m, budget {budget}")
    print(f"{'task':>4} {'success':>9} {'rate':>6} {'steps':>6} {'wall s':>7}")
    for task_index in sorted({r.task for r in results}):
        rows = [r for r in results if r.task == task_index]
        wins = sum(r.success for r in rows)
        steps = np.mean([r.steps for r in rows])
        wall = np.mean([r.wall_s for r in rows])
        print(f"{task_index:>4} {wins:>4d}/{len(rows):<4d} {wins / len(rows):6.0%} {steps:6.0f} {wall:7.1f}")
    if results:
        wins = sum(r.success for r in results)
        wall = np.mean([r.wall_s for r in results])
        print(f" all {wins:>4d}/{len(results):<4d} {wins / len(results):6.0%} {'':6} {wall:7.1f}")
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ for r in results], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
