"""Cost of training one agentic policy for a whole suite: decisions per second of `train --tasks
all` with 1 and with 2 simulation workers, in one run so both see the same machine, and the wall
time that extrapolates to 20k, 100k and 1M decisions on N cores.

Each arm is a real `train` run (action server, supervisor and trainer processes, PPO updates
included) on the suite's ten tasks, dealt round-robin in blocks, on the scripted expert without
self-recovery under the training mix of settings. The rate is training decisions over the
training phase's wall time (reference collection and the evaluation excluded: pass the same
--references to both arms, and to later runs, so the libraries are collected once). Per core:
the rate divided by the workers. The extrapolation assumes every further pair of cores adds what
the second worker added to the first (the measured scaling efficiency), and is only that.

    .venv/bin/python benchmarks/bench_suite_training.py --decisions 1500 --references references
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.train import TrainConfig, run_train  # noqa: E402

BUDGETS = (20_000, 100_000, 1_000_000)


def hours(decisions: int, rate: float) -> str:
    return f"{decisions / rate / 3600:.1f} h"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--tasks", default="all")
    parser.add_argument("--decisions", type=int, default=1500, help="training decisions per arm")
    parser.add_argument("--references", type=Path, default=Path("references"), help="shared reference libraries")
    parser.add_argument("--reference-successes", type=int, default=50, help="per library collected if missing")
    parser.add_argument("--cores", type=int, nargs="+", default=[2, 8, 32], help="core counts to extrapolate to")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            cfg = TrainConfig(
                suite=args.suite,
                tasks=args.tasks,
                eval_tasks="0",
                decisions=args.decisions,
                eval_episodes=1,
                eval_settings=["standard"],
                baselines=["always-execute"],
                workers=workers,
                backend_options={"recover": False},
                references=args.references,
                reference_successes=args.reference_successes,
                run_dir=Path(tmp) / f"w{workers}",
            )
            summary = run_train(cfg, progress=False)
            seconds = summary["timings"]["training_s"]
            rows[workers] = {"decisions": summary["decisions"], "training_s": seconds}
            rows[workers]["rate"] = summary["decisions"] / seconds
            print(f"{workers} worker(s): {summary['decisions']} decisions in {seconds:.0f} s", flush=True)
    one, two = rows[1]["rate"], rows[2]["rate"]
    efficiency = two / (2 * one)
    print(f"\n{args.suite}, tasks {args.tasks}: decisions per second")
    print(f"  1 worker : {one:6.2f}  ({one:.2f} per core)")
    print(
        f"  2 workers: {two:6.2f}  ({two / 2:.2f} per core), {two / one:.2f}x one worker, efficiency {efficiency:.0%}"
    )
    print("\nwall time, extrapolated (one worker per core):")
    print("  cores  " + "  ".join(f"{b:>9,}" for b in BUDGETS))
    table = {}
    for cores in sorted(set([1, *args.cores])):
        rate = one if cores == 1 else one * cores * efficiency
        table[cores] = {b: b / rate for b in BUDGETS}
        print(f"  {cores:5d}  " + "  ".join(f"{hours(b, rate):>9}" for b in BUDGETS))
    if args.out:
        args.out.write_text(json.dumps({"arms": rows, "efficiency": efficiency, "wall_s": table}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
