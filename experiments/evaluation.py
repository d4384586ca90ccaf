"""Paired evaluation of agentic policies: success rates with 95% confidence intervals, the
paired difference against always-execute, the table a person reads and the plots.

Paired: every policy runs the same episodes (initial state, disturbance schedule and the frozen
policy's seed all follow from the run seed), so a difference between two policies is measured
on the same episodes and its interval comes from the per-episode differences.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from agentic_exec.contract import ALWAYS_EXECUTE, RECOVERY_MODE_NAMES

Z95 = 1.959963984540054
#: The `task` of a row pooled over every evaluated task.
POOLED = "all"


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (well-behaved at 0 and n, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # it holds p; rounding alone can put a bound a hair past it at 0 or n successes
    return (min(max(0.0, centre - half), p), max(min(1.0, centre + half), p))


def paired_difference(a: list[bool], b: list[bool], z: float = Z95) -> tuple[float, float, float]:
    """Mean of a - b over paired binary outcomes and its 95% interval.

    The interval is Agresti and Min's for paired proportions: half an observation is added to
    each cell of the 2 x 2 table of outcomes before the Wald interval is taken. Unlike the plain
    Wald interval it does not collapse to a point when no pair differs (10 of 10 equal pairs do
    not prove the policies equal), and it covers well at small n."""
    if len(a) != len(b):
        raise ValueError(f"paired samples differ in length: {len(a)} vs {len(b)}")
    if not a:
        return (0.0, -1.0, 1.0)
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    mean = float(x.mean() - y.mean())
    only_a, only_b = float(np.sum(x & ~y)) + 0.5, float(np.sum(~x & y)) + 0.5
    n = len(x) + 2.0
    diff = (only_a - only_b) / n
    half = z * math.sqrt(max((only_a + only_b) - (only_a - only_b) ** 2 / n, 0.0)) / n
    return (mean, max(-1.0, diff - half), min(1.0, diff + half))


def outcomes_by_episode(episodes: list[dict]) -> dict[str, bool]:
    """episode_id -> success, from episodes.jsonl rows."""
    return {r["episode_id"]: bool(r["success"]) for r in episodes}


def compare(results: dict[str, dict[str, list[dict]]], baseline: str = ALWAYS_EXECUTE) -> list[dict]:
    """Rows (setting, policy, n, successes, rate, ci, delta vs baseline with ci, recoveries) from
    results[setting][policy] = episode rows. Only episodes every policy of a setting finished count."""
    rows = []
    for setting, by_policy in results.items():
        outcome = {p: outcomes_by_episode(eps) for p, eps in by_policy.items()}
        common_ids = set.intersection(*(set(o) for o in outcome.values())) if outcome else set()
        common = sorted(common_ids)
        base = [outcome[baseline][e] for e in common] if baseline in outcome else None
        for policy, eps in by_policy.items():
            wins = [outcome[policy][e] for e in common]
            k, n = sum(wins), len(wins)
            lo, hi = wilson_interval(k, n)
            row = {"setting": setting, "policy": policy, "episodes": n, "successes": k, "rate": k / n if n else 0.0}
            row.update(ci=[lo, hi])
            if base is not None and policy != baseline:
                mean, dlo, dhi = paired_difference(wins, base)
                row.update(delta=mean, delta_ci=[dlo, dhi])
            kept = [r for r in eps if r["episode_id"] in common_ids]
            row["recoveries"] = {m: sum(r["recoveries"][m] for r in kept) for m in RECOVERY_MODE_NAMES}
            row["mean_steps"] = float(np.mean([r["steps"] for r in kept])) if kept else 0.0
            rows.append(row)
    return rows


def compare_tasks(
    results: dict[str, dict[str, list[dict]]], tasks: list[int], baseline: str = ALWAYS_EXECUTE
) -> list[dict]:
    """`compare`'s rows with a `task` key: with one task its rows; with several, per setting the
    rows of each task (its episodes only) and then the rows pooled over them (task `POOLED`): every
    pooled difference is paired episode by episode, like a task's."""
    if len(tasks) == 1:
        return [{**row, "task": tasks[0]} for row in compare(results, baseline)]
    rows = []
    for setting, by_policy in results.items():
        for task in [*tasks, POOLED]:
            kept = {p: [r for r in eps if task == POOLED or r["task_index"] == task] for p, eps in by_policy.items()}
            rows += [{**row, "task": task} for row in compare({setting: kept}, baseline)]
    return rows


def task_groups(rows: list[dict]) -> tuple[list[dict], tuple[float, float]]:
    """`plot_comparison`'s rows and figure size for `compare_tasks` rows: a group per setting, or per
    setting and task (the pooled one last) when the rows hold several tasks."""
    if not any(r["task"] == POOLED for r in rows):
        return rows, (7.0, 4.0)
    labelled = [
        {**r, "setting": f"{r['setting']}\n{'pooled' if r['task'] == POOLED else 'task ' + str(r['task'])}"}
        for r in rows
    ]
    groups = len({r["setting"] for r in labelled})
    return labelled, (max(7.0, 1.1 * groups), 4.5)


def format_delta(row: dict, decimals: int) -> str:
    """A row's paired difference as "+d pts [lo, hi]" (percentage points), "-" for the baseline."""
    if "delta" not in row:
        return "-"
    lo, hi = row["delta_ci"]
    return f"{row['delta'] * 100:+.{decimals}f} pts [{lo * 100:+.{decimals}f}, {hi * 100:+.{decimals}f}]"


def comparison_table(rows: list[dict], title: str):
    from rich.table import Table

    table = Table(title=title)
    by_task = any(r.get("task") == POOLED for r in rows)
    if by_task:
        table.add_column("task")
    for name in (
        "setting",
        "policy",
        "success",
        "rate [95% CI]",
        "vs always-execute [95% CI]",
        "retry/repair/reset",
        "mean steps",
    ):
        table.add_column(name, justify="left" if name in ("setting", "policy") else "right")
    for r in rows:
        delta = format_delta(r, 1)
        rec = r["recoveries"]
        table.add_row(
            *(["pooled" if r["task"] == POOLED else str(r["task"])] if by_task else []),
            r["setting"],
            r["policy"],
            f"{r['successes']}/{r['episodes']}",
            f"{r['rate']:.0%} [{r['ci'][0]:.0%}, {r['ci'][1]:.0%}]",
            delta,
            f"{rec['RETRY']}/{rec['REPAIR']}/{rec['RESET']}",
            f"{r['mean_steps']:.0f}",
        )
    return table


def verdicts(rows: list[dict], policy: str = "learned") -> list[str]:
    """One plain sentence per setting: is `policy`'s paired difference to the baseline outside its
    95% interval, and which modes did it choose; with `compare_tasks` rows of several tasks, one per
    task and setting, then the pooled one."""
    several = any(r.get("task") == POOLED for r in rows)
    lines = []
    for r in rows:
        if r["policy"] != policy or "delta" not in r:
            continue
        where = "" if r.get("task") in (None, POOLED) or not several else f"task {r['task']}, "
        lo, hi = r["delta_ci"]
        gain = f"{r['delta'] * 100:+.1f} pts [{lo * 100:+.1f}, {hi * 100:+.1f}] over {r['episodes']} paired episodes"
        if lo > 0:
            verdict = f"a gain ({gain}): the interval excludes zero"
        elif hi < 0:
            verdict = f"a loss ({gain}): the interval excludes zero"
        else:
            verdict = f"no difference shown ({gain}): the interval includes zero"
        rec = r["recoveries"]
        modes = ", ".join(f"{n} {m}" for m, n in rec.items() if n) or "EXECUTE only"
        pooled = " (pooled over the tasks)" if several and r.get("task") == POOLED else ""
        lines.append(f"{where}{r['setting']}{pooled}: {policy} vs. always-execute: {verdict}; it chose {modes}.")
    return lines


def modes_by_outcome(results: dict[str, dict[str, list[dict]]], baseline: str = ALWAYS_EXECUTE) -> list[dict]:
    """Where each supervisor intervened, by how the baseline's paired episode ended: per setting
    and kind ("success" or the baseline's failure kind, `sim_worker.oracle.FAILURES`) the number
    of episodes and, per other policy, its RETRY / REPAIR / RESET there, the episodes it won (the
    baseline failed, it succeeded) and lost (the reverse). Episodes every policy finished only."""
    from sim_worker.oracle import FAILURES

    order = {kind: i for i, kind in enumerate(("success", *FAILURES))}
    rows = []
    for setting, by_policy in results.items():
        if baseline not in by_policy:
            continue
        by_id = {p: {r["episode_id"]: r for r in eps} for p, eps in by_policy.items()}
        common = set.intersection(*(set(e) for e in by_id.values()))
        kinds: dict[str, dict] = {}
        for episode_id in sorted(common):
            base = by_id[baseline][episode_id]
            kind = "success" if base["success"] else (base.get("failure") or "budget")
            row = kinds.setdefault(kind, {"setting": setting, "kind": kind, "episodes": 0, "policies": {}})
            row["episodes"] += 1
            for policy, episodes in by_id.items():
                if policy == baseline:
                    continue
                r = episodes[episode_id]
                counts = row["policies"].setdefault(
                    policy, {**dict.fromkeys(RECOVERY_MODE_NAMES, 0), "won": 0, "lost": 0}
                )
                for mode in RECOVERY_MODE_NAMES:
                    counts[mode] += r["recoveries"][mode]
                counts["won"] += int(r["success"] and not base["success"])
                counts["lost"] += int(base["success"] and not r["success"])
        rows += sorted(kinds.values(), key=lambda row: order.get(row["kind"], len(order)))
    return rows


def modes_table(rows: list[dict], title: str, baseline: str = ALWAYS_EXECUTE):
    """`modes_by_outcome` as a rich table: one line per setting and kind, a column per policy."""
    from rich.table import Table

    policies = list(dict.fromkeys(p for r in rows for p in r["policies"]))
    table = Table(title=title)
    table.add_column("setting")
    table.add_column(f"{baseline}'s episode")
    table.add_column("n", justify="right")
    for policy in policies:
        table.add_column(f"{policy}: retry/repair/reset (won, lost)", justify="right")
    for r in rows:
        cells = []
        for policy in policies:
            c = r["policies"].get(policy)
            cells.append("-" if c is None else f"{c['RETRY']}/{c['REPAIR']}/{c['RESET']} ({c['won']}, {c['lost']})")
        table.add_row(r["setting"], r["kind"].replace("_", " "), str(r["episodes"]), *cells)
    return table


def plot_comparison(rows: list[dict], path: Path, title: str, figsize: tuple[float, float] = (7, 4)) -> None:
    """Grouped bars: success rate per policy in each setting, with 95% intervals. A setting's
    label may span several lines ("policy\nsetting"); the legend goes below them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = list(dict.fromkeys(r["setting"] for r in rows))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    width = 0.8 / max(len(policies), 1)
    fig, ax = plt.subplots(figsize=figsize)
    for i, policy in enumerate(policies):
        xs, ys, err = [], [], [[], []]
        for j, setting in enumerate(settings):
            (r,) = [r for r in rows if r["setting"] == setting and r["policy"] == policy] or [None]
            if r is None:
                continue
            xs.append(j + (i - (len(policies) - 1) / 2) * width)
            ys.append(r["rate"])
            err[0].append(r["rate"] - r["ci"][0])
            err[1].append(r["ci"][1] - r["rate"])
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=policy)
    ax.set_xticks(range(len(settings)), settings)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(title)
    lines = max((s.count("\n") + 1 for s in settings), default=1)
    below = -0.04 - 0.06 * lines
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, below), ncol=len(policies), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def running_mean(y: np.ndarray, k: int) -> np.ndarray:
    """Mean of the last k finite values at each point (fewer at the start), NaN where none is."""
    out = np.full(len(y), np.nan)
    for i in range(len(y)):
        window = y[max(0, i - k + 1) : i + 1]
        window = window[np.isfinite(window)]
        if window.size:
            out[i] = window.mean()
    return out


def plot_training_curve(
    metrics_file: Path, path: Path, title: str, references: dict[str, float] | None = None, window: int | None = None
) -> None:
    """Per update of the training episodes: success rate (with `references`, e.g. always-execute's
    evaluated success, as dashed lines, and the greedy evaluations of DAgger students, phase
    "dagger-eval", as a line of markers), episode return and the share of each recovery mode,
    against decisions; raw points faint, a running mean over `window` updates (default a tenth of
    them) drawn over them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (
        [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
        if metrics_file.exists()
        else []
    )
    evaluated = [r for r in rows if "eval/success_rate" in r]
    rows = [r for r in rows if "eval/success_rate" not in r]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    if rows or evaluated:
        x = np.array([r["decisions"] for r in rows])
        k = window or max(1, len(rows) // 10)
        panels = (
            (axes[0], "success rate", [("charts/success_rate", "training episodes", "C0")]),
            (axes[1], "episode return", [("charts/episode_return", "training episodes", "C0")]),
            (
                axes[2],
                "share of decisions",
                [(f"charts/decisions_{m}", m.upper(), f"C{i + 1}") for i, m in enumerate(("retry", "repair", "reset"))],
            ),
        )
        for ax, label, series in panels:
            for key, name, color in series:
                y = np.array([r.get(key, np.nan) for r in rows], dtype=float)
                ax.plot(x, y, ".", color=color, alpha=0.25, markersize=4)
                ax.plot(x, running_mean(y, k), color=color, label=f"{name} (mean of {k})")
            ax.set_xlabel("training decisions")
            ax.set_ylabel(label)
        if evaluated:
            axes[0].plot(
                [r["decisions"] for r in evaluated],
                [r["eval/success_rate"] for r in evaluated],
                "o-",
                color="C3",
                label=f"each round's student, greedy ({evaluated[0]['eval/episodes']} evaluation episodes)",
            )
        for i, (name, value) in enumerate((references or {}).items()):
            axes[0].axhline(value, color=f"C{i + 4}", linestyle="--", label=name)
        for ax in axes:
            ax.legend(fontsize=7)
    else:
        axes[0].text(0.5, 0.5, "no update ran", ha="center")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
