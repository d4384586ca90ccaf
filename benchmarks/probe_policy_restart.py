"""Does a frozen policy survive being restarted mid-episode? A diagnostic for any backend.

Every RETRY / REPAIR ends with a `Reset` of the frozen policy's episode (a fresh attempt seed,
and for a policy with memory, an empty observation history). Whether a supervisor can help at
all depends on whether the policy still works after that. This runs the same LIBERO episodes
twice, in process and without a supervisor: once plainly, once with one `Reset` of the policy
(attempt seed 1) at its first call at or after a step drawn uniformly from the first half of the
budget, the arm left where it is. Both runs see the same initial states and policy seeds, so the
difference is paired. Prints both success counts, the paired difference with a 95% interval,
and how the failures ended; asserts nothing.

    python benchmarks/probe_policy_restart.py --backend diffusion --option checkpoint=policies/diffusion \
        --suite libero_spatial --task 0 --episodes 20
"""

from __future__ import annotations

import argparse
import collections
import logging
import sys

import numpy as np

from agentic_exec.observation import Observation
from agentic_exec.policy import PolicyBackend
from agentic_exec.suites import init_state_of
from experiments.evaluation import paired_difference
from services.action_server.backend import create_backend
from services.action_server.cli import parse_options
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, attempt_seed, episode_seed, run_episode


class RestartOnce(PolicyBackend):
    """`inner`, with one Reset of the episode (attempt 1's seed) before the first call at or after
    `at_step`: what a rollback does to the policy, without the rollback's motion."""

    def __init__(self, inner: PolicyBackend, at_step: int, seed: int) -> None:
        self.inner, self.at_step, self.seed, self.restarted_at = inner, at_step, seed, None

    def metadata(self):
        return self.inner.metadata()

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.inner.reset(episode_id, task_id, seed)

    def infer(self, obs: Observation) -> np.ndarray:
        if self.restarted_at is None and obs.step >= self.at_step:
            self.inner.reset(obs.episode_id, obs.task_id, attempt_seed(self.seed, 1))
            self.restarted_at = obs.step
        return self.inner.infer(obs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="scripted")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    backend = create_backend(args.backend, **parse_options(args.option))
    meta = backend.metadata()
    env = LiberoEnv(LiberoEnvConfig.for_policy(meta, args.suite, args.task))
    rng = np.random.default_rng(args.seed)
    outcomes: dict[str, list[bool]] = {"plain": [], "restarted": []}
    failures: dict[str, collections.Counter] = {k: collections.Counter() for k in outcomes}
    late = 0
    for e in range(args.episodes):
        spec = EpisodeSpec(args.suite, args.task, init_state_of(e), episode_seed(args.seed, args.suite, args.task, e))
        at = int(rng.integers(0, env.max_steps // 2 + 1))
        for name in outcomes:
            source = backend if name == "plain" else RestartOnce(backend, at, spec.seed)
            record = run_episode(env, source, spec, DisturbanceConfig())
            outcomes[name].append(record.success)
            if not record.success:
                failures[name][record.failure or record.end_reason] += 1
            if name == "restarted" and source.restarted_at is None:
                late += 1  # the episode ended before the restart step
        print(f"episode {e}: restart at {at}: plain {outcomes['plain'][-1]}, restarted {outcomes['restarted'][-1]}")
    env.close()
    mean, lo, hi = paired_difference(outcomes["restarted"], outcomes["plain"])
    print(f"\n{args.backend} {args.suite} task {args.task}, {args.episodes} paired episodes (seed {args.seed})")
    for name in outcomes:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(failures[name].items())) or "-"
        print(f"  {name:<10} {int(sum(outcomes[name]))}/{args.episodes}   failures: {kinds}")
    print(
        f"  restarted - plain: {mean * 100:+.0f} pts [{lo * 100:+.0f}, {hi * 100:+.0f}]"
        f" ({late} episodes ended before their restart step)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
