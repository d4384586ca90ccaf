"""Where the first rollback after a push takes the arm, read from stored episodes (no simulation).

For every pushed episode of an `oracle-push` (or any supervised) rollout directory whose first
non-EXECUTE decision comes after the push began: the end-effector's distance from where it was
when the push began, at that decision and when the rollback ended, split by when the push fell
(early: before step 30, while the arm is still in the air on these tasks; late: after). Prints
medians per group and the success of each group.

    .venv/bin/python benchmarks/push_rollbacks.py \
        runs/skip-pushed-spatial/dp-suite-spatial/disturbance/oracle-push/libero_spatial
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_worker.run_dir import RunDir  # noqa: E402

EARLY_STEPS = 30


def first_rollbacks(run_dir: Path) -> list[dict]:
    """One row per pushed episode with a rollback after the push began."""
    rows = []
    store = RunDir(run_dir)
    for line in (run_dir / "episodes.jsonl").read_text().splitlines():
        episode = json.loads(line)
        start = episode.get("disturbed_at")
        after = [d for d in episode["decisions"] if start is not None and d["step"] >= start and "rollback" in d]
        if not after:
            continue
        first = after[0]
        proprio = np.load(store.episode_file(episode))["proprio"][:, :3]
        # proprio[k] is the state before step k: the pose when the push began is proprio[start]
        pre = proprio[start]
        at_decision = proprio[first["step"] + 1]
        end = proprio[min(first["step"] + 1 + first.get("rollback_steps", 0), len(proprio) - 1)]
        rows.append(
            {
                "episode": episode["episode_id"],
                "early": start < EARLY_STEPS,
                "success": episode["success"],
                "at_decision_m": float(np.linalg.norm(at_decision - pre)),
                "after_rollback_m": float(np.linalg.norm(end - pre)),
            }
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="rollout directories (each with episodes.jsonl)")
    args = parser.parse_args()
    missing = [str(d) for d in args.run_dirs if not (d / "episodes.jsonl").is_file()]
    if missing:
        parser.error(f"no episodes.jsonl in {', '.join(missing)}")
    rows = [row for d in args.run_dirs for row in first_rollbacks(d)]
    print(f"{'push':<8}{'episodes':>10}{'success':>10}{'median cm at decision':>24}{'median cm after rollback':>27}")
    for name, early in (("early", True), ("late", False)):
        group = [r for r in rows if r["early"] == early]
        if not group:
            continue
        at = np.median([r["at_decision_m"] for r in group]) * 100
        after = np.median([r["after_rollback_m"] for r in group]) * 100
        wins = sum(r["success"] for r in group)
        print(f"{name:<8}{len(group):>10}{wins:>10}{at:>24.1f}{after:>27.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
