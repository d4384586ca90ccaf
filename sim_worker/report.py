"""What a person sees at the end of a rollout: a per-task table and a success plot."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table

from agentic_exec.suites import task_info


def success_table(summary: dict) -> Table:
    """Per-task success table; the last row is the whole run. Supervised runs add recoveries."""
    supervised = bool(summary.get("supervisor"))
    title = f"{summary['suite']} - success per task (budget {summary['budget']} steps)"
    if supervised:
        title += f", supervisor {summary['supervisor']}"
    table = Table(title=title)
    for name, justify in [
        ("task", "right"),
        ("instruction", "left"),
        ("episodes", "right"),
        ("success", "right"),
        ("rate", "right"),
        ("mean steps", "right"),
        ("disturbed", "right"),
    ]:
        table.add_column(name, justify=justify)
    if supervised:
        table.add_column("retry/repair/reset", justify="right")
    for task, row in summary["per_task"].items():
        instruction = task_info(summary["suite"], int(task)).instruction
        cells = [task, instruction, str(row["episodes"]), str(row["successes"]), f"{row['success_rate']:.0%}",
                 f"{row['mean_steps']:.0f}", str(row["disturbed"])]  # fmt: skip
        table.add_row(*cells, *([_recoveries(row["recoveries"])] if supervised else []))
    table.add_section()
    cells = ["all", "", str(summary["episodes"]), str(summary["successes"]), f"{summary['success_rate']:.0%}", "", ""]
    table.add_row(*cells, *([_recoveries(summary["recoveries"])] if supervised else []))
    return table


def _recoveries(counts: dict) -> str:
    return f"{counts['RETRY']}/{counts['REPAIR']}/{counts['RESET']}"


def episode_table(episodes: list[dict]) -> Table:
    """One row per supervised episode: outcome, length, disturbance and the recoveries carried out."""
    table = Table(title="episodes")
    for name in ("task", "init", "success", "end", "steps", "disturbed at", "recovery steps", "decisions"):
        table.add_column(name, justify="left" if name == "decisions" else "right")
    for r in sorted(episodes, key=lambda r: (r["task_index"], r["init_state"])):
        decisions = ", ".join(f"{d['mode']}@{d['step']}" for d in r["decisions"]) or "-"
        disturbed = "-" if r["disturbed_at"] is None else str(r["disturbed_at"])
        end = r["end_reason"] + (f" ({r['failure']})" if r.get("failure") and r["failure"] != r["end_reason"] else "")
        table.add_row(str(r["task_index"]), str(r["init_state"]), "yes" if r["success"] else "no", end,
                      str(r["steps"]), disturbed, str(r["recovery_steps"]), decisions)  # fmt: skip
    return table


def print_report(summary: dict, console: Console | None = None, episodes: list[dict] | None = None) -> None:
    """Print the tables; supervised runs of at most 40 episodes also list every episode."""
    console = console or Console()
    if summary.get("supervisor") and episodes and len(episodes) <= 40:
        console.print(episode_table(episodes))
    console.print(success_table(summary))
    failures = summary.get("failures")
    if failures:
        console.print("failures ended as: " + ", ".join(f"{k} {v}" for k, v in failures.items()))
    policy = summary.get("policy")
    if policy:
        console.print(f"policy: {policy['backend']} {policy['version']} ({policy['description']})")
    startup = summary.get("worker_startup") or []
    if startup:
        first = startup[0]
        console.print(
            f"worker start-up: import {first.get('import_s', 0):.1f} s, env construction "
            f"{sum(s['construct_s'] for s in startup) / len(startup):.1f} s (mean of {len(startup)})"
        )
    console.print(
        f"{summary['episodes']} episodes in {summary['wall_s']:.0f} s; {summary['steps_per_s_per_worker']:.0f} "
        f"steps/s per worker, {summary['steps_per_s_total']:.0f} steps/s in all; mean reset "
        f"{summary['mean_reset_s'] * 1e3:.0f} ms"
    )
    console.print(f"results: {summary['run_dir']}")


def plot_success(summary: dict, path: Path) -> Path | None:
    """Bar chart of success per task; None when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    tasks = list(summary["per_task"])
    rates = [summary["per_task"][t]["success_rate"] * 100 for t in tasks]
    fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(tasks) + 2), 3))
    ax.bar(tasks, rates, color="#4c72b0")
    ax.axhline(summary["success_rate"] * 100, color="#dd8452", ls="--", label=f"all: {summary['success_rate']:.0%}")
    ax.set(xlabel="task", ylabel="success (%)", ylim=(0, 100), title=f"{summary['suite']} success per task")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
