"""The paper's Table I from an evaluation's episodes: success without (always-execute) and with
each supervisor per frozen policy x setting x suite, the paired difference with its 95%
interval, per-task rows, and the average difference per suite beside the paper's.

Paired: a difference is taken over the episodes both supervisors finished (the same initial
state, disturbance schedule and policy seed), its interval is `evaluation.paired_difference`'s.
A RESET ends an episode as a failure (`EpisodeRecord.success` is False), so it counts as one.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from agentic_exec.contract import ALWAYS_EXECUTE

#: The paper's average improvement (percentage points) of its agentic policy per suite and setting.
PAPER_DELTA: dict[str, dict[str, float]] = {
    "standard": {"libero_spatial": 5.1, "libero_object": 5.4, "libero_goal": 6.6, "libero_10": 13.7},
    "disturbance": {"libero_spatial": 25.7, "libero_object": 27.4, "libero_goal": 28.3, "libero_10": 39.2},
}
ALL_TASKS = "all"
CSV_COLUMNS = (
    "frozen",
    "setting",
    "suite",
    "task",
    "supervisor",
    "episodes",
    "successes",
    "rate",
    "ci_low",
    "ci_high",
    "delta",
    "delta_low",
    "delta_high",
)


def table_rows(
    episodes: dict[tuple[str, str, str], list[dict]],
    frozen: list[str],
    settings: list[str],
    supervisors: list[str],
    selection: dict[str, list[int]],
    baseline: str = ALWAYS_EXECUTE,
    covered: dict[str, list[str]] | None = None,
) -> list[dict]:
    """One row per frozen policy x setting x suite x task ("all" for the suite) x supervisor:
    `evaluation.compare`'s figures (episodes, successes, rate, ci, delta and delta_ci against
    `baseline`, recoveries) on the episodes every supervisor finished. `covered`: supervisor ->
    the suites it runs on (None: all); on the others it has no rows."""
    from experiments.evaluation import compare

    rows = []
    for f in frozen:
        for setting in settings:
            for suite, tasks in selection.items():
                for task in [ALL_TASKS, *tasks]:

                    def keep(r, suite=suite, task=task) -> bool:
                        return r["suite"] == suite and (task == ALL_TASKS or r["task_index"] == task)

                    here = [s for s in supervisors if covered is None or suite in covered.get(s, selection)]
                    by_sup = {s: [r for r in episodes.get((f, setting, s), []) if keep(r)] for s in here}
                    for row in compare({setting: by_sup}, baseline=baseline):
                        rows.append({"frozen": f, "suite": suite, "task": task, "supervisor": row.pop("policy"), **row})
    return rows


def averages(rows: list[dict]) -> list[dict]:
    """Per setting x suite x supervisor: the mean over frozen policies of the suite's paired
    difference, beside the paper's (None where it has none)."""
    out: dict[tuple, dict] = {}
    for r in rows:
        if r["task"] != ALL_TASKS or "delta" not in r or not r["episodes"]:
            continue
        key = (r["setting"], r["suite"], r["supervisor"])
        out.setdefault(key, {"deltas": []})["deltas"].append(r["delta"])
    return [
        {
            "setting": s,
            "suite": suite,
            "supervisor": sup,
            "frozen_policies": len(v["deltas"]),
            "mean_delta": sum(v["deltas"]) / len(v["deltas"]),
            "paper_delta": PAPER_DELTA.get(s, {}).get(suite),
        }
        for (s, suite, sup), v in out.items()
    ]


def _pct(x: float) -> str:
    return f"{x * 100:.1f}"


def _cell(row: dict | None) -> str:
    if row is None or not row["episodes"]:
        return "-"
    return f"{_pct(row['rate'])} ({row['successes']}/{row['episodes']})"


def markdown(table: dict, command: str = "") -> str:
    """Table I (suites as rows, per frozen policy and setting), the averages beside the paper's
    and the per-task rows, with what the columns mean."""
    from experiments.evaluation import format_delta

    rows, baseline = table["rows"], table["baseline"]
    others = [s for s in table["supervisors"] if s != baseline]
    index = {(r["frozen"], r["setting"], r["suite"], r["task"], r["supervisor"]): r for r in rows}
    lines = [
        "# Table I: success without and with each supervisor",
        "",
        f"Success rate in % (successes/episodes) without a supervisor ({baseline}) and with each, and the "
        "paired difference in percentage points with its 95% interval (Agresti-Min over the same episodes: "
        "initial state, disturbance schedule and policy seed). A RESET counts as a failure. "
        f"{table['episodes']} episodes per task; generated {table['generated']}.",
    ]
    if command:
        lines += ["", "```bash", command, "```"]
    columns = [f"w/o ({baseline})", *(c for s in others for c in (s, f"Δ {s} [95% CI]"))]

    def header(first: str) -> str:
        return "| " + " | ".join([first, *columns]) + " |"

    rule = "|" + "---|" * (len(columns) + 1)

    def line(first: str, key: tuple) -> str:
        cells = [_cell(index.get((*key, baseline)))]
        for s in others:
            r = index.get((*key, s))
            cells += [_cell(r), format_delta(r, 1) if r else "-"]
        return f"| {first} | " + " | ".join(cells) + " |"

    for f in table["frozen"]:
        for setting in table["settings"]:
            lines += ["", f"## {f}, {setting}", "", header("suite"), rule]
            lines += [line(suite, (f, setting, suite, ALL_TASKS)) for suite in table["selection"]]
    if table["averages"]:
        lines += [
            "",
            "## Average difference per suite (percentage points), beside the paper's",
            "",
            "Mean over the frozen policies above of each suite's paired difference; the paper's is its agentic "
            "policy's average improvement (its Table I).",
            "",
            "| setting | suite | supervisor | frozen policies | measured Δ | paper's Δ |",
            "|---|---|---|---|---|---|",
        ]
        for a in table["averages"]:
            paper = "-" if a["paper_delta"] is None else f"{a['paper_delta']:+.1f}"
            lines.append(
                f"| {a['setting']} | {a['suite']} | {a['supervisor']} | {a['frozen_policies']} "
                f"| {a['mean_delta'] * 100:+.1f} | {paper} |"
            )
    for f in table["frozen"]:
        for setting in table["settings"]:
            lines += ["", f"### Per task: {f}, {setting}", "", header("task"), rule]
            for suite, tasks in table["selection"].items():
                lines += [line(f"{suite}/{t}", (f, setting, suite, t)) for t in tasks]
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict]) -> str:
    """The rows in long form, one line per frozen x setting x suite x task x supervisor (rates
    and differences as fractions; empty difference cells for the baseline)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        delta = [r["delta"], *r["delta_ci"]] if "delta" in r else ["", "", ""]
        writer.writerow(
            [r["frozen"], r["setting"], r["suite"], r["task"], r["supervisor"], r["episodes"], r["successes"]]
            + [f"{v:.4f}" for v in (r["rate"], *r["ci"])]
            + [f"{v:.4f}" if v != "" else "" for v in delta]
        )
    return out.getvalue()


def write(table: dict, directory: Path, command: str = "") -> None:
    """table1.md, table1.csv and table1.json in `directory`."""
    (directory / "table1.md").write_text(markdown(table, command))
    (directory / "table1.csv").write_text(to_csv(table["rows"]))
    (directory / "table1.json").write_text(json.dumps(table, indent=1) + "\n")


def build(
    episodes: dict[tuple[str, str, str], list[dict]],
    frozen: list[str],
    settings: list[str],
    supervisors: list[str],
    selection: dict[str, list[int]],
    episodes_per_task: int,
    generated: str,
    covered: dict[str, list[str]] | None = None,
) -> dict:
    """Table I as data (what table1.json holds): its rows, the averages, and what they cover
    (`covered`: supervisor -> its suites, None: every suite)."""
    rows = table_rows(episodes, frozen, settings, supervisors, selection, covered=covered)
    return {
        "baseline": ALWAYS_EXECUTE,
        "frozen": frozen,
        "settings": settings,
        "supervisors": supervisors,
        "covered": covered or {s: list(selection) for s in supervisors},
        "selection": selection,
        "episodes": episodes_per_task,
        "generated": generated,
        "rows": rows,
        "averages": averages(rows),
        "paper_delta": PAPER_DELTA,
    }
