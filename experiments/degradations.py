"""Degradation labels of an evaluation's decisions and the paper's Figure 6 (the decision
distribution per degradation type), from the stored episodes alone.

Every non-EXECUTE decision of every episode gets a label (`agentic_exec.method.degradation`)
from the facts its episode file saved; the rows go to labels.jsonl, the counts to figure6.json
and the plot to figure6.png, all in the run directory.
"""

from __future__ import annotations

import json
from pathlib import Path

from agentic_exec.contract import RECOVERY_MODE_NAMES
from agentic_exec.method.degradation import DEGRADATION_TITLES, DEGRADATIONS, UNLABELLED, label_episode

LABELS_FILE, FIGURE_DATA, FIGURE = "labels.jsonl", "figure6.json", "figure6.png"


def label_rows(cells: list[tuple[str, str, str, Path, list[dict]]], duration: int) -> list[dict]:
    """One row per non-EXECUTE decision: frozen, setting, supervisor, episode, step, mode,
    degradation. `cells`: (frozen, setting, supervisor, rollout run directory, its episodes);
    `duration`: the disturbance's length in control steps."""
    import numpy as np

    from sim_worker.run_dir import RunDir

    out = []
    for frozen, setting, supervisor, directory, episodes in cells:
        run = RunDir(directory)
        for row in episodes:
            if not row["decisions"]:
                continue
            path = run.episode_file(row)
            arrays = np.load(path) if path.exists() else None
            try:
                labels = label_episode(row, arrays, duration)
            finally:
                if arrays is not None:
                    arrays.close()
            for d, label in zip(row["decisions"], labels, strict=True):
                out.append(
                    {
                        "frozen": frozen,
                        "setting": setting,
                        "supervisor": supervisor,
                        "episode_id": row["episode_id"],
                        "success": row["success"],
                        "step": d["step"],
                        "nominal_step": d["nominal_step"],
                        "mode": d["mode"],
                        "degradation": label,
                    }
                )
    return out


def distribution(labels: list[dict]) -> dict:
    """Figure 6's data: per supervisor, per degradation type, decisions per mode (RETRY, REPAIR,
    RESET), pooled over frozen policies and settings; and the same per frozen x setting x supervisor."""
    kinds = [*DEGRADATIONS, UNLABELLED]

    def counts(rows) -> dict:
        table = {k: dict.fromkeys(RECOVERY_MODE_NAMES, 0) for k in kinds}
        for r in rows:
            table[r["degradation"]][r["mode"]] += 1
        return {k: v for k, v in table.items() if k != UNLABELLED or sum(v.values())}

    supervisors = list(dict.fromkeys(r["supervisor"] for r in labels))
    groups = list(dict.fromkeys((r["frozen"], r["setting"], r["supervisor"]) for r in labels))
    return {
        "modes": list(RECOVERY_MODE_NAMES),
        "degradations": kinds,
        "pooled": {s: counts(r for r in labels if r["supervisor"] == s) for s in supervisors},
        "by_group": [
            {
                "frozen": f,
                "setting": st,
                "supervisor": s,
                "counts": counts(r for r in labels if (r["frozen"], r["setting"], r["supervisor"]) == (f, st, s)),
            }
            for f, st, s in groups
        ],
    }


def plot(data: dict, path: Path) -> None:
    """Per supervisor, per degradation type: its decisions stacked by mode (the bar's height is
    how many met that type, its segments what the supervisor chose)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    supervisors = list(data["pooled"]) or ["(no decisions)"]
    fig, axes = plt.subplots(1, len(supervisors), figsize=(4.2 * len(supervisors), 4.4), squeeze=False)
    for ax, sup in zip(axes[0], supervisors, strict=True):
        table = data["pooled"].get(sup, {})
        kinds = [k for k in data["degradations"] if k in table]
        bottom = [0] * len(kinds)
        for i, mode in enumerate(data["modes"]):
            n = [table[k][mode] for k in kinds]
            ax.bar(range(len(kinds)), n, bottom=bottom, color=f"C{i + 1}", label=mode)
            bottom = [b + x for b, x in zip(bottom, n, strict=True)]
        for j, total in enumerate(bottom):
            ax.text(j, total, str(total), ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(kinds)), [DEGRADATION_TITLES.get(k, k) for k in kinds], rotation=35, ha="right")
        ax.tick_params(axis="x", labelsize=8)
        ax.set_ylim(0, max([*bottom, 1]) * 1.15)
        ax.set_title(sup)
        ax.set_ylabel("decisions")
    handles, names = axes[0][0].get_legend_handles_labels()
    # below the panels: above them it ran into the title when there is only one panel
    fig.legend(handles, names, loc="lower center", fontsize=8, ncol=max(len(names), 1), frameon=False)
    fig.suptitle("Figure 6: decisions per degradation type", x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(labels: list[dict], directory: Path) -> dict:
    """labels.jsonl, figure6.json and figure6.png in `directory`; returns the figure's data."""
    (directory / LABELS_FILE).write_text("".join(json.dumps(r) + "\n" for r in labels))
    data = distribution(labels)
    (directory / FIGURE_DATA).write_text(json.dumps(data, indent=1) + "\n")
    plot(data, directory / FIGURE)
    return data
