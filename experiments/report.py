"""The analyses of an evaluation run directory and its one-page HTML report, from the stored
episodes and training logs alone (no simulation):

    table3.md, table3.json      Table III (`analyses.table_three`)
    table4.md, table4.json      Table IV (`analyses.table_four`)
    figure3.png, figure3.json   Figure 3 (`analyses.figure_three`)
    figure7.png, figure7.json   Figure 7 (`analyses.figure_seven`)
    figure5.png, figure5.json   Figure 5, when the config names training runs (`learning_curves`)
    report.html                 Table I, Figures 6, 7, 3, 5 and Tables III, IV on one self-contained page

`experiments.eval_report.write_report` calls `write_analyses` and `write_html` after Table I and
Figure 6; `agentic-exec eval` ends with it and `agentic-exec report` reruns it on a stored run.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path

from experiments.grid import EvalConfig

HTML_FILE = "report.html"
#: Figure 5's panels: metrics.jsonl column -> axis title.
TRAINING_METRICS = {
    "charts/episode_return": "training reward (episode return)",
    "charts/success_rate": "training success rate",
}


def figure_five_data(configs: dict[str, list[Path]], window: int) -> dict:
    """Per metric and configuration, `learning_curves.curve_bands`' band over its runs, or
    {"missing": why} where its runs did not log that metric."""
    from experiments.learning_curves import curve_bands

    curves: dict[str, dict] = {}
    for key in TRAINING_METRICS:
        curves[key] = {}
        for label, runs in configs.items():
            try:
                curves[key][label] = curve_bands({label: runs}, key, window)[label]
            except ValueError as exc:  # a run without that column (an older DAgger run logs no return)
                curves[key][label] = {"missing": str(exc)}
    return {
        "window": window,
        "metrics": TRAINING_METRICS,
        "runs": {label: [str(r) for r in runs] for label, runs in configs.items()},
        "curves": curves,
    }


def _dump(data: dict, path: Path) -> None:
    path.write_text(json.dumps(data, indent=1) + "\n")


def write_analyses(cfg: EvalConfig) -> dict:
    """Tables III and IV and Figures 3, 7 (and 5 with training runs) into `cfg.run_dir`; returns
    the file names written and what the replay left out."""
    from experiments import analyses, analysis_plots
    from experiments.grid import training_runs
    from experiments.quality_replay import replay_run

    out = cfg.run_dir
    groups, missing = replay_run(cfg)
    table3 = {**analyses.table_three(groups, cfg.delta_steps), "episodes_without_file": missing}
    table4 = {**analyses.table_four(groups), "episodes_without_file": missing}
    figure3 = analyses.figure_three(groups)
    figure7 = analyses.figure_seven(groups)
    _dump(table3, out / "table3.json")
    (out / "table3.md").write_text(analyses.table_three_markdown(table3))
    _dump(table4, out / "table4.json")
    (out / "table4.md").write_text(analyses.table_four_markdown(table4))
    _dump(figure3, out / "figure3.json")
    analysis_plots.figure_three(figure3, out / "figure3.png")
    _dump(figure7, out / "figure7.json")
    analysis_plots.figure_seven(figure7, out / "figure7.png")
    files = ["table3.md", "table3.json", "table4.md", "table4.json", "figure3.png", "figure3.json"]
    files += ["figure7.png", "figure7.json"]
    if cfg.training:
        figure5 = figure_five_data(training_runs(cfg.training), cfg.training_window)
        _dump(figure5, out / "figure5.json")
        analysis_plots.figure_five(figure5, out / "figure5.png")
        files += ["figure5.png", "figure5.json"]
    else:  # a figure left from an earlier report would no longer match the config
        for name in ("figure5.png", "figure5.json"):
            (out / name).unlink(missing_ok=True)
    return {"files": files, "episodes_without_file": missing}


# --- HTML -------------------------------------------------------------------------------------


def _inline(text: str) -> str:
    """Escaped text with `code` spans."""
    parts = re.split(r"`([^`]*)`", text)
    return "".join(f"<code>{html.escape(p)}</code>" if i % 2 else html.escape(p) for i, p in enumerate(parts))


def markdown_html(text: str, demote: int = 1) -> str:
    """HTML of the Markdown the tables are written in (headings, paragraphs, fenced code, pipe
    tables; headings `demote` levels down): only that subset, so no Markdown library is needed."""
    out: list[str] = []
    paragraph: list[str] = []
    lines = text.splitlines()
    i = 0

    def flush() -> None:
        if paragraph:
            out.append(f"<p>{_inline(' '.join(paragraph))}</p>")
            paragraph.clear()

    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            flush()
            end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
            out.append("<pre><code>" + html.escape("\n".join(lines[i + 1 : end])) + "</code></pre>")
            i = end + 1
            continue
        if heading := re.match(r"(#+) (.*)", line):
            flush()
            level = min(len(heading.group(1)) + demote, 6)
            out.append(f"<h{level}>{_inline(heading.group(2))}</h{level}>")
        elif line.startswith("|"):
            flush()
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip() for c in lines[i].strip().strip("|").split("|")]
                if not all(re.fullmatch(r":?-+:?", c) for c in cells):
                    rows.append(cells)
                i += 1
            head, *body = rows
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr></thead><tbody>")
            out += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in body]
            out.append("</tbody></table>")
            continue
        elif line.strip():
            paragraph.append(line.strip())
        else:
            flush()
        i += 1
    flush()
    return "\n".join(out)


def _image(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.name)}" src="data:image/png;base64,{data}">'


def _figure(directory: Path, name: str, title: str, caption: str, data: list[str]) -> str:
    links = ", ".join(f'<a href="{html.escape(d)}">{html.escape(d)}</a>' for d in data)
    return (
        f'<section id="{name}"><h2>{html.escape(title)}</h2><p>{_inline(caption)}</p>'
        f"{_image(directory / (name + '.png'))}<p class=data>data: {links}</p></section>"
    )


def _table(directory: Path, name: str, formats: tuple[str, ...] = ("md", "json")) -> str:
    body = markdown_html((directory / f"{name}.md").read_text())
    links = ", ".join(f'<a href="{name}.{ext}">{name}.{ext}</a>' for ext in formats)
    return f'<section id="{name}">{body}<p class=data>data: {links}</p></section>'


_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1150px; margin: 1.5em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
h3 { font-size: 1.05em; } h4 { font-size: 0.95em; }
table { border-collapse: collapse; font-size: 0.82em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: left; } th { background: #f0f0f0; }
pre { background: #f6f6f6; padding: 0.5em; overflow-x: auto; font-size: 0.85em; }
img { max-width: 100%; } .data { font-size: 0.8em; color: #555; } nav a { margin-right: 1em; }
"""


def write_html(cfg: EvalConfig, generated: str, wall_s: float) -> Path:
    """report.html in `cfg.run_dir`: every table and figure the directory holds, images inlined
    (the page is one file), each with a link to its data."""
    d = cfg.run_dir
    k = cfg.delta_steps
    sections = [
        ("table1", "Table I", _table(d, "table1", ("md", "csv", "json"))),
        (
            "figure6",
            "Figure 6",
            _figure(
                d,
                "figure6",
                "Figure 6: decisions per degradation type",
                "Every non-EXECUTE decision labelled from the simulator facts its episode saved, stacked by mode.",
                ["figure6.json", "labels.jsonl"],
            ),
        ),
        (
            "figure7",
            "Figure 7",
            _figure(
                d,
                "figure7",
                "Figure 7: decisions in (q_local, q_global) space",
                "Every decision (one each K = 5 nominal steps, EXECUTE included) at the scores it was made on, "
                "coloured by the mode chosen; scores replayed from the stored episodes.",
                ["figure7.json"],
            ),
        ),
        ("table3", "Table III", _table(d, "table3")),
        ("table4", "Table IV", _table(d, "table4")),
        (
            "figure3",
            "Figure 3",
            _figure(
                d,
                "figure3",
                "Figure 3: quality over the episode",
                "q_local and q_global of successful and failed episodes over normalised time (control steps taken / "
                "the episode's), median with the 5-95 percentile band across episodes.",
                ["figure3.json"],
            ),
        ),
    ]
    if (d / "figure5.png").is_file():
        sections.append(
            (
                "figure5",
                "Figure 5",
                _figure(
                    d,
                    "figure5",
                    "Figure 5: training curves",
                    "Training reward and success over training decisions from each run's checkpoints/metrics.jsonl, "
                    f"mean over seeds with its 95% t interval (running mean over {cfg.training_window} rows).",
                    ["figure5.json"],
                ),
            )
        )
    else:
        note = "No training runs given (`--training LABEL=RUN[,RUN...]` to `eval` or `report`)."
        sections.append(
            ("figure5", "Figure 5", f'<section id="figure5"><h2>Figure 5</h2><p>{_inline(note)}</p></section>')
        )
    nav = " ".join(f'<a href="#{name}">{html.escape(title)}</a>' for name, title, _ in sections)
    spent = f"; {wall_s / 60:.1f} min of evaluation in all" if wall_s else ""
    head = (
        f"<h1>Evaluation report: {html.escape(str(d.name))}</h1>"
        f"<p>Generated {html.escape(generated)} from the stored episodes of <code>{html.escape(str(d))}</code>"
        f"{spent}. Table III measures the change {k} nominal steps after each decision. docs/evaluation.md says "
        "how every statistic is computed.</p>"
        f"<nav>{nav}</nav>"
    )
    page = (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>agentic-exec eval: {html.escape(d.name)}</title><style>{_STYLE}</style></head>\n<body>\n"
        + head
        + "\n"
        + "\n".join(body for _, _, body in sections)
        + "\n</body></html>\n"
    )
    path = d / HTML_FILE
    path.write_text(page)
    return path
