"""The analyses' figures, each drawn from its data file's content alone (`experiments.analyses`,
`experiments.report`): Figure 3 (quality over normalised time), Figure 5 (learning curves over
training seeds) and Figure 7 (decisions in (q_local, q_global) space)."""

from __future__ import annotations

from pathlib import Path

#: Mode colours, as Figure 6 draws them (RETRY C1, REPAIR C2, RESET C3); EXECUTE in grey.
MODE_COLOURS = {"EXECUTE": "0.6", "RETRY": "C1", "REPAIR": "C2", "RESET": "C3"}
OUTCOME_COLOURS = {"success": "C2", "failure": "C3"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)


def figure_three(data: dict, path: Path) -> None:
    """One row per supervisor, q_local and q_global side by side: per outcome the median over its
    episodes and the percentile band."""
    plt = _pyplot()
    sups = list(data["pooled"]) or ["(no episodes)"]
    fig, axes = plt.subplots(len(sups), 2, figsize=(9, 2.6 * len(sups) + 0.6), squeeze=False, sharex=True)
    low, high = data["band"]
    for row, sup in zip(axes, sups, strict=True):
        bands = data["pooled"].get(sup)
        for ax, key in zip(row, ("q_local", "q_global"), strict=True):
            ax.set_title(f"{sup}: {key}", fontsize=9)
            ax.set_ylim(-0.02, 1.02)
            if bands is None:
                continue
            for outcome, colour in OUTCOME_COLOURS.items():
                b = bands[outcome][key]
                if b is None:
                    continue
                n = bands[outcome]["episodes"]
                ax.plot(bands["time"], b["median"], color=colour, label=f"{outcome} ({n})")
                ax.fill_between(bands["time"], b["low"], b["high"], color=colour, alpha=0.2, linewidth=0)
            ax.legend(fontsize=7, loc="lower left")
    for ax in axes[-1]:
        ax.set_xlabel("normalised time in the episode")
    fig.suptitle(f"Figure 3: quality over the episode, median and {low:g}-{high:g} percentile band", x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    _save(fig, path)


def figure_seven(data: dict, path: Path) -> None:
    """One panel per supervisor: each decision at its (q_local, q_global), coloured by mode."""
    plt = _pyplot()
    sups = list(data["pooled"]) or ["(no decisions)"]
    fig, axes = plt.subplots(1, len(sups), figsize=(3.8 * len(sups), 4.0), squeeze=False)
    for ax, sup in zip(axes[0], sups, strict=True):
        points = data["pooled"].get(sup, {})
        for mode in data["modes"]:
            xy = points.get(mode, [])
            if not xy:
                continue
            big = mode != "EXECUTE"  # the rare recoveries drawn over the many EXECUTEs
            ax.scatter(
                [p[0] for p in xy],
                [p[1] for p in xy],
                s=14 if big else 4,
                alpha=0.8 if big else 0.3,
                color=MODE_COLOURS.get(mode, "k"),
                label=f"{mode} ({len(xy)})",
                zorder=3 if big else 2,
                linewidths=0,
            )
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("q_local")
        ax.set_ylabel("q_global")
        ax.set_title(sup, fontsize=10)
        if points:
            ax.legend(fontsize=7, loc="lower left")
    fig.suptitle("Figure 7: decisions in (q_local, q_global) space", x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _save(fig, path)


def figure_five(data: dict, path: Path) -> None:
    """Training reward and success over decisions, one line per configuration with its 95% band
    over seeds (`learning_curves.draw`); a panel whose metric no run logged says so."""
    import textwrap

    from experiments.learning_curves import draw

    plt = _pyplot()
    fig, axes = plt.subplots(1, len(data["metrics"]), figsize=(5.2 * len(data["metrics"]), 4.2), squeeze=False)
    handles: dict[str, object] = {}
    for ax, (key, title) in zip(axes[0], data["metrics"].items(), strict=True):
        bands = {label: b for label, b in data["curves"][key].items() if "mean" in b}
        draw(ax, bands)
        ax.set_ylabel(title)
        ax.set_title(key, fontsize=9)
        missing = [label for label, b in data["curves"][key].items() if "mean" not in b]
        if missing:
            note = textwrap.fill("not logged by " + ", ".join(missing), 50)
            ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center", va="center", fontsize=8)
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    # one legend under the panels: configuration labels are long and would cover the curves
    if handles:
        fig.legend(handles.values(), handles.keys(), loc="lower center", fontsize=7, ncol=1, frameon=False)
    fig.suptitle("Figure 5: training curves, 95% band over seeds", x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0.06 * max(len(handles), 1) + 0.04, 1, 0.94))
    _save(fig, path)
