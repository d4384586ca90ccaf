"""Learning curves over training seeds with 95% bands: one line per configuration, the mean over
its runs (one per seed) of each run's running mean, and the band of Student's t interval of that
mean across seeds at every point of a common decision grid.

    python -m experiments.learning_curves --out curves.png \
        "paper PPO=runs/a-s0,runs/a-s1,runs/a-s2" "warm start=runs/b-s0,runs/b-s1,runs/b-s2"

Each run is a `train` run directory (its checkpoints/metrics.jsonl is read). `--key
eval/success_rate --window 1` draws the greedy evaluations of DAgger rounds
(`train --round-eval-episodes`); `--reference "always-execute=0.26"` adds a dashed line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.evaluation import running_mean

#: Two-sided 95% Student t quantiles by degrees of freedom (1..10); beyond, the normal's.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def t95(dof: int) -> float:
    return _T95[dof - 1] if 1 <= dof <= len(_T95) else 1.96


def run_curve(run_dir: Path, key: str, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(decisions, running mean of `key`) of one run."""
    metrics = Path(run_dir) / "checkpoints" / "metrics.jsonl"
    if not metrics.is_file():
        raise FileNotFoundError(f"{metrics} not found: is {run_dir} a train run directory?")
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if key in r]  # e.g. eval/success_rate: the greedy evaluations' rows only
    if not rows:
        raise ValueError(f"{metrics} has no {key!r} rows")
    x = np.array([r["decisions"] for r in rows], dtype=float)
    y = np.array([r.get(key, np.nan) for r in rows], dtype=float)
    return x, running_mean(y, window)


def band(curves: list[tuple[np.ndarray, np.ndarray]], points: int = 100):
    """Mean and 95% t-interval across curves on a grid over the decisions all of them cover."""
    start = max(c[0][0] for c in curves)
    stop = min(c[0][-1] for c in curves)
    grid = np.linspace(start, stop, points) if stop > start else np.array([start])
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    mean = ys.mean(axis=0)
    if len(curves) < 2:
        return grid, mean, mean, mean
    half = t95(len(curves) - 1) * ys.std(axis=0, ddof=1) / np.sqrt(len(curves))
    return grid, mean, mean - half, mean + half


def parse_runs(spec: str) -> tuple[str, list[Path]]:
    """A configuration "LABEL=RUN[,RUN...]" as (label, runs); ValueError on another form."""
    label, sep, runs = spec.partition("=")
    paths = [Path(r) for r in runs.split(",") if r]
    if not sep or not label or not paths:
        raise ValueError(f"{spec!r}: expected LABEL=RUN[,RUN...]")
    return label, paths


def curve_bands(configs: dict[str, list[Path]], key: str, window: int, points: int = 100) -> dict[str, dict]:
    """Per configuration, the `band` of its runs' curves of `key`: its seeds, the decisions grid,
    the mean and the 95% interval (JSON-able)."""
    out = {}
    for label, runs in configs.items():
        grid, mean, lo, hi = band([run_curve(r, key, window) for r in runs], points)
        out[label] = {
            "seeds": len(runs),
            "decisions": grid.tolist(),
            "mean": mean.tolist(),
            "low": lo.tolist(),
            "high": hi.tolist(),
        }
    return out


def draw(ax, bands: dict[str, dict], references: dict[str, float] | None = None) -> None:
    """`curve_bands`' lines and bands on `ax`, and dashed reference lines."""
    for i, (label, b) in enumerate(bands.items()):
        ax.plot(b["decisions"], b["mean"], color=f"C{i}", label=f"{label} ({b['seeds']} seeds)")
        ax.fill_between(b["decisions"], b["low"], b["high"], color=f"C{i}", alpha=0.2)
    for j, (label, value) in enumerate((references or {}).items()):
        ax.axhline(value, color=f"C{len(bands) + j}", linestyle="--", label=label)
    ax.set_xlabel("training decisions")


def plot(
    configs: dict[str, list[Path]],
    out: Path,
    key: str,
    window: int,
    title: str,
    references: dict[str, float] | None = None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = curve_bands(configs, key, window)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    draw(ax, bands, references)
    ax.set_ylabel(key.rsplit("/", 1)[-1].replace("_", " "))
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("configs", nargs="+", metavar="LABEL=RUN[,RUN...]", help="a configuration and its runs")
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write")
    parser.add_argument("--key", default="charts/success_rate", help="the metrics.jsonl column to draw")
    parser.add_argument("--window", type=int, default=5, help="updates in each run's running mean")
    parser.add_argument("--title", default="learning curves, 95% band over seeds")
    parser.add_argument(
        "--reference", action="append", default=[], metavar="LABEL=VALUE", help="a dashed horizontal line (repeatable)"
    )
    args = parser.parse_args(argv)
    references = {}
    for spec in args.reference:
        label, sep, value = spec.partition("=")
        try:
            references[label] = float(value)
        except ValueError:
            parser.error(f"--reference {spec!r}: expected LABEL=NUMBER")
        if not sep or not label:
            parser.error(f"--reference {spec!r}: expected LABEL=NUMBER")
    configs: dict[str, list[Path]] = {}
    for spec in args.configs:
        try:
            label, runs = parse_runs(spec)
        except ValueError as exc:
            parser.error(str(exc))
        configs[label] = runs
    try:
        plot(configs, args.out, args.key, args.window, args.title, references)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
