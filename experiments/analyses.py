"""The paper's analyses of an evaluation, as data: Table III (the change of q_local and q_global a
fixed number of nominal steps after each decision, per mode), Table IV (recoveries and episode
length on successful episodes, paired against always-execute), Figure 3 (q_local and q_global
over normalised time, successful against failed episodes, median and percentile band) and
Figure 7 (the decisions in (q_local, q_global) space).

Everything here is a function of `quality_replay.EpisodeScores` lists, so each statistic can be
checked on small constructed episodes (tests/unit/test_analyses.py). Each analysis is given
pooled per supervisor (over frozen policies, settings and suites) and per frozen policy x setting
x supervisor (`by_group`).
"""

from __future__ import annotations

import numpy as np

from agentic_exec.contract import ALWAYS_EXECUTE, ExecutionMode
from experiments.quality_replay import EpisodeScores, Group

#: Every mode, in the order of the tables.
MODES = tuple(m.name for m in ExecutionMode)
#: Nominal steps after a decision at which Table III measures the change: the quality window W
#: (QualityConfig.window), so q_local's window then holds only steps taken after the decision.
DELTA_STEPS = 10
#: Figure 3's percentile band and its grid of normalised times.
BAND = (5.0, 95.0)
TIME_POINTS = 101


def _mean(x: list[float]) -> float | None:
    return float(np.mean(x)) if x else None


def _std(x: list[float]) -> float | None:
    """Sample standard deviation (n - 1); None below two values."""
    return float(np.std(x, ddof=1)) if len(x) >= 2 else None


def _pooled(groups: dict[Group, list], supervisor: str) -> list:
    return [e for (_, _, s), eps in groups.items() if s == supervisor for e in eps]


def _supervisors(groups: dict[Group, list]) -> list[str]:
    return list(dict.fromkeys(s for _, _, s in groups))


# --- Table III --------------------------------------------------------------------------------


def decision_deltas(episode: EpisodeScores, steps: int) -> list[tuple[str, float, float] | tuple[str, None, None]]:
    """(mode, Δq_local, Δq_global) of each decision: the scores `steps` nominal steps after it
    minus those at it; (mode, None, None) where the episode ended before that (a RESET always)."""
    out = []
    for d in episode.decisions:
        i = d["nominal_step"] - 1
        j = i + steps
        if j < len(episode.q_local):
            out.append(
                (
                    d["mode"],
                    float(episode.q_local[j] - episode.q_local[i]),
                    float(episode.q_global[j] - episode.q_global[i]),
                )
            )
        else:
            out.append((d["mode"], None, None))
    return out


def delta_rows(episodes: list[EpisodeScores], steps: int = DELTA_STEPS) -> list[dict]:
    """Table III's rows of one set of episodes, one per mode: decisions, those measured (the
    episode went on `steps` more nominal steps), mean and sample std of Δq_local and Δq_global,
    and the fraction of measured decisions with Δq_global > 0."""
    deltas = [x for e in episodes for x in decision_deltas(e, steps)]
    rows = []
    for mode in MODES:
        mine = [x for x in deltas if x[0] == mode]
        dl = [x[1] for x in mine if x[1] is not None]
        dg = [x[2] for x in mine if x[2] is not None]
        rows.append(
            {
                "mode": mode,
                "decisions": len(mine),
                "measured": len(dl),
                "dq_local_mean": _mean(dl),
                "dq_local_std": _std(dl),
                "dq_global_mean": _mean(dg),
                "dq_global_std": _std(dg),
                "p_dq_global_positive": float(np.mean(np.asarray(dg) > 0)) if dg else None,
            }
        )
    return rows


def table_three(groups: dict[Group, list[EpisodeScores]], steps: int = DELTA_STEPS) -> dict:
    """Table III as data: per supervisor (pooled) and per group, `delta_rows`."""
    return {
        "steps": steps,
        "pooled": {s: delta_rows(_pooled(groups, s), steps) for s in _supervisors(groups)},
        "by_group": [
            {"frozen": f, "setting": st, "supervisor": s, "rows": delta_rows(eps, steps)}
            for (f, st, s), eps in groups.items()
        ],
    }


# --- Table IV ---------------------------------------------------------------------------------


def paired(base: list[EpisodeScores], other: list[EpisodeScores]) -> list[tuple[EpisodeScores, EpisodeScores]]:
    """(without, with) for every episode both sets finished, in `other`'s order."""
    by_id = {e.episode_id: e for e in base}
    return [(by_id[e.episode_id], e) for e in other if e.episode_id in by_id]


def recovery_row(pairs: list[tuple[EpisodeScores, EpisodeScores]]) -> dict:
    """Table IV's row of a supervisor from its (without, with) pairs:

    - successes: episodes it succeeded on; recoveries_per_success: mean RETRY + REPAIR count over
      them, recovery_steps_per_success the rollback steps, steps_per_success their mean length
      (and steps_per_success_without that of the successes without it: not paired);
    - both: episodes that succeeded with and without it; on them recoveries_per_both, steps_without
      and steps_with (mean control steps, rollbacks included), the paired increase with - without
      (mean, sample std) and relative_increase = mean increase / steps_without;
    - rescued: successes with it that failed without it (no length to compare with)."""
    wins = [w for _, w in pairs if w.success]
    both = [(b, w) for b, w in pairs if b.success and w.success]
    increase = [w.steps - b.steps for b, w in both]
    without = _mean([b.steps for b, _ in both])
    mean_increase = _mean(increase)
    return {
        "episodes": len(pairs),
        "successes": len(wins),
        "successes_without": sum(b.success for b, _ in pairs),
        "recoveries_per_success": _mean([w.recoveries for w in wins]),
        "recovery_steps_per_success": _mean([w.recovery_steps for w in wins]),
        "steps_per_success": _mean([w.steps for w in wins]),
        "steps_per_success_without": _mean([b.steps for b, _ in pairs if b.success]),
        "both": len(both),
        "recoveries_per_both": _mean([w.recoveries for _, w in both]),
        "steps_without": without,
        "steps_with": _mean([w.steps for _, w in both]),
        "steps_increase_mean": mean_increase,
        "steps_increase_std": _std(increase),
        "relative_increase": mean_increase / without if both and without else None,
        "rescued": sum(w.success and not b.success for b, w in pairs),
    }


def table_four(groups: dict[Group, list[EpisodeScores]], baseline: str = ALWAYS_EXECUTE) -> dict:
    """Table IV as data: each supervisor's `recovery_row` against `baseline` on the same episodes,
    per frozen policy x setting and pooled over them (the pairs of every group together)."""
    by_group, pooled = [], {}
    for (f, st, s), eps in groups.items():
        if s == baseline or (f, st, baseline) not in groups:
            continue
        pairs = paired(groups[(f, st, baseline)], eps)
        pooled.setdefault(s, []).extend(pairs)
        by_group.append({"frozen": f, "setting": st, "supervisor": s, **recovery_row(pairs)})
    return {"baseline": baseline, "pooled": {s: recovery_row(p) for s, p in pooled.items()}, "by_group": by_group}


# --- Figure 3 ---------------------------------------------------------------------------------


def normalised_time(episode: EpisodeScores) -> np.ndarray:
    """Each nominal step's place in its episode: (control step + 1) / the episode's control steps,
    in (0, 1]; rollbacks take time, and the scores hold through them."""
    return (episode.t + 1.0) / max(episode.steps, 1)


def resample(episode: EpisodeScores, key: str, grid: np.ndarray) -> np.ndarray:
    """The episode's `key` score on `grid` (normalised times), linearly interpolated between its
    nominal steps; before the first the first value (the scores start at 1), after the last the last."""
    values = getattr(episode, key)
    if not len(values):
        return np.full(len(grid), np.nan)
    return np.interp(grid, normalised_time(episode), values)


def percentile_band(curves: np.ndarray, band: tuple[float, float] = BAND) -> dict | None:
    """Median and the `band` percentiles (linear interpolation between order statistics) across
    curves [episodes, points] at every point; None without curves."""
    curves = np.asarray(curves, dtype=float)
    if curves.ndim != 2 or not len(curves):
        return None
    low, median, high = np.percentile(curves, [band[0], 50.0, band[1]], axis=0)
    return {"median": median.tolist(), "low": low.tolist(), "high": high.tolist()}


def score_bands(episodes: list[EpisodeScores], points: int = TIME_POINTS, band: tuple[float, float] = BAND) -> dict:
    """Figure 3's data of one set of episodes: per outcome (success, failure) its episode count and
    the `percentile_band` of q_local and q_global on `points` normalised times 0..1."""
    grid = np.linspace(0.0, 1.0, points)
    out = {"time": grid.tolist()}
    for outcome, eps in (
        ("success", [e for e in episodes if e.success]),
        ("failure", [e for e in episodes if not e.success]),
    ):
        out[outcome] = {"episodes": len(eps)}
        for key in ("q_local", "q_global"):
            curves = np.stack([resample(e, key, grid) for e in eps]) if eps else np.empty((0, points))
            out[outcome][key] = percentile_band(curves, band)
    return out


def figure_three(
    groups: dict[Group, list[EpisodeScores]], points: int = TIME_POINTS, band: tuple[float, float] = BAND
) -> dict:
    return {
        "band": list(band),
        "pooled": {s: score_bands(_pooled(groups, s), points, band) for s in _supervisors(groups)},
    }


# --- Figure 7 ---------------------------------------------------------------------------------


def decision_points(episodes: list[EpisodeScores]) -> dict[str, list[list[float]]]:
    """Mode -> [q_local, q_global] of each of its decisions (rounded to 4 decimals)."""
    out: dict[str, list[list[float]]] = {m: [] for m in MODES}
    for e in episodes:
        for d in e.decisions:
            out[d["mode"]].append([round(d["q_local"], 4), round(d["q_global"], 4)])
    return out


def figure_seven(groups: dict[Group, list[EpisodeScores]]) -> dict:
    return {"modes": list(MODES), "pooled": {s: decision_points(_pooled(groups, s)) for s in _supervisors(groups)}}


# --- tables as Markdown -----------------------------------------------------------------------


def _num(x: float | None, fmt: str = "+.3f") -> str:
    return "-" if x is None else format(x, fmt)


def _pm(mean: float | None, std: float | None, decimals: int = 3) -> str:
    if mean is None:
        return "-"
    text = f"{mean:+.{decimals}f}"
    return f"{text} ± {std:.{decimals}f}" if std is not None else text


def table_three_markdown(table: dict) -> str:
    lines = [
        "# Table III: change of the quality scores after each decision",
        "",
        f"Δq = q {table['steps']} nominal steps after the decision minus q at it (rollback steps do not count), "
        "mean ± sample std over the decisions whose episode went on that long ('measured'), and the fraction of "
        "them with Δq_global > 0. Pooled over frozen policies, settings and suites; q scores replayed from the "
        "stored episodes.",
        "",
        "| supervisor | mode | decisions | measured | Δq_local | Δq_global | P(Δq_global > 0) |",
        "|---|---|---|---|---|---|---|",
    ]
    for sup, rows in table["pooled"].items():
        for r in rows:
            if not r["decisions"]:
                continue
            p = "-" if r["p_dq_global_positive"] is None else f"{r['p_dq_global_positive']:.2f}"
            lines.append(
                f"| {sup} | {r['mode']} | {r['decisions']} | {r['measured']} "
                f"| {_pm(r['dq_local_mean'], r['dq_local_std'])} "
                f"| {_pm(r['dq_global_mean'], r['dq_global_std'])} | {p} |"
            )
    return "\n".join(lines) + "\n"


def table_four_markdown(table: dict) -> str:
    base = table["baseline"]
    lines = [
        "# Table IV: recoveries and episode length on successful episodes",
        "",
        f"Per supervisor against {base} (without it) on the same episodes, pooled over frozen policies, settings "
        "and suites. Recoveries: RETRY and REPAIR decisions per successful episode; steps: mean control steps per "
        "successful episode (in brackets those of the successes without it). On the episodes that succeeded "
        "both with and without the supervisor: mean control steps (rollback steps included) and the paired "
        "length increase (mean ± sample std, and relative to the length without). Rescued: successes that failed "
        "without it.",
        "",
        "| supervisor | successes (w/o) | recoveries / success | steps / success (w/o) | both succeeded "
        "| recoveries / episode (both) | steps w/o | steps with | increase | relative | rescued |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sup, r in table["pooled"].items():
        rel = "-" if r["relative_increase"] is None else f"{r['relative_increase'] * 100:+.1f}%"
        lines.append(
            f"| {sup} | {r['successes']}/{r['episodes']} ({r['successes_without']}) "
            f"| {_num(r['recoveries_per_success'], '.2f')} "
            f"| {_num(r['steps_per_success'], '.1f')} ({_num(r['steps_per_success_without'], '.1f')}) "
            f"| {r['both']} | {_num(r['recoveries_per_both'], '.2f')} "
            f"| {_num(r['steps_without'], '.1f')} | {_num(r['steps_with'], '.1f')} "
            f"| {_pm(r['steps_increase_mean'], r['steps_increase_std'], 1)} | {rel} | {r['rescued']} |"
        )
    return "\n".join(lines) + "\n"
