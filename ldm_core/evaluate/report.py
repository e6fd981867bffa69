"""The evaluation report: threshold curve (PNG + CSV), per-library and per-env tables, headline counts, IQM.

Written to storage next to the evaluation record (`result.report_prefix`) as ``report.md`` (for a terminal or a
Git host), ``report.html`` (self-contained, the PNG inlined), ``threshold.png``, ``threshold.csv``, ``scores.csv``
and ``summary.json``. `compare` overlays the curves of several evaluations (the paper's model-size figure).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ldm_core.evaluate.result import EnvResult, EvaluationResult, report_prefix
from ldm_core.evaluate.scores import HEADLINE_PCT, THRESHOLDS_PCT, Summary, summarize
from ldm_core.storage import Store

ANCHOR_RULE = (
    "poor / reference = mean training return over the first / last 10% of episodes of the env's reference run; "
    "with several included runs on one env, the run with the highest last-10% return is the anchor."
)


def _fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.{digits}f}"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


@dataclass(frozen=True)
class Table:
    """A header and rows of cells, rendered to Markdown, HTML or CSV."""

    header: list[str]
    rows: list[list[str]]

    def markdown(self) -> str:
        """GitHub-flavoured Markdown table."""
        lines = ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in self.rows]
        return "\n".join(lines)

    def html(self) -> str:
        """An HTML table."""
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in self.rows)
        return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def env_table(result: EvaluationResult) -> Table:
    """Per env: library, env, LDM mean return, poor, reference, normalised score, anchor run, note."""
    rows = []
    for e in sorted(result.envs, key=lambda e: (e.library, e.env_id)):
        note = e.error or ("reference == poor: not scored" if e.anchors.degenerate else "")
        flat = [r for ro in e.episode_returns for r in ro]
        rows.append([
            e.library, e.env_id, _fmt(e.mean_return), str(len(flat)), _fmt(e.poor), _fmt(e.reference),
            _pct(e.score), e.anchor_candidate or "", note,
        ])
    return Table(["library", "env", "LDM return", "episodes", "poor", "reference", "normalized",
                  "anchor candidate", "note"], rows)


def library_table(result: EvaluationResult) -> Table:
    """Per library: envs, envs scored, counts at the headline thresholds, IQM and mean of normalised scores."""
    by_lib: dict[str, list[EnvResult]] = defaultdict(list)
    for e in result.envs:
        by_lib[e.library].append(e)
    rows = []
    for lib in sorted(by_lib):
        s = summarize([e.score for e in by_lib[lib]], n_boot=200)
        scored = [x for x in (e.score for e in by_lib[lib]) if x is not None]
        mean = sum(scored) / len(scored) if scored else None
        rows.append([lib, str(s.envs), str(s.scored)] + [str(s.counts[p]) for p in HEADLINE_PCT]
                    + [_pct(s.iqm), _pct(mean)])
    return Table(["library", "envs", "scored"] + [f"≥ {p}%" for p in HEADLINE_PCT] + ["IQM", "mean"], rows)


def plot_curves(curves: dict[str, list[int]], total: int, title: str) -> bytes:
    """PNG of one or more threshold curves (#envs ≥ x% of reference over x = 0..150%)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for label, curve in curves.items():
        ax.step(THRESHOLDS_PCT, curve, where="post", linewidth=2, label=label)
    for p in HEADLINE_PCT:
        ax.axvline(p, color="grey", linestyle=":", linewidth=1)
    ax.set_xlim(0, THRESHOLDS_PCT[-1])
    ax.set_ylim(0, max(1, total) * 1.05)
    ax.set_xlabel("threshold x (% of reference-policy performance)")
    ax.set_ylabel("# environments with score ≥ x")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.yaxis.get_major_locator().set_params(integer=True)
    if len(curves) > 1 or next(iter(curves), ""):
        ax.legend(loc="lower left")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def curves_csv(curves: dict[str, list[int]]) -> str:
    """CSV with one column per curve: threshold_pct, <label>…"""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    labels = list(curves)
    w.writerow(["threshold_pct"] + labels)
    for i, x in enumerate(THRESHOLDS_PCT):
        w.writerow([x] + [curves[lb][i] for lb in labels])
    return buf.getvalue()


def scores_csv(result: EvaluationResult) -> str:
    """CSV of the per-env numbers (machine-readable twin of the env table)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["library", "env_id", "mean_return", "episodes", "poor", "reference", "normalized",
                "anchor_run", "anchor_candidate", "runs_on_env", "error"])
    for e in result.envs:
        w.writerow([e.library, e.env_id, e.mean_return, sum(len(r) for r in e.episode_returns), e.poor,
                    e.reference, e.score, e.anchor_run, e.anchor_candidate, e.runs_on_env, e.error or ""])
    return buf.getvalue()


def _notes(result: EvaluationResult, summary: Summary) -> list[str]:
    notes = [
        f"Protocol: {result.rollouts} fresh rollouts × {result.episodes} episodes per env; context empty at the "
        "start of each rollout and kept across its episodes; deterministic argmax under the action-space mask"
        + (f"; episodes capped at {result.max_steps_per_episode} steps" if result.max_steps_per_episode else "")
        + ".",
        f"Normalized score = (LDM mean return − poor) / (reference − poor). {ANCHOR_RULE}",
    ]
    degenerate = [e.key for e in result.envs if e.error is None and e.anchors.degenerate]
    if degenerate:
        notes.append(f"{len(degenerate)} env(s) with reference == poor are listed but not scored (the ratio is "
                     f"undefined) and left out of the curve, counts and IQM: {', '.join(degenerate)}.")
    failed = [f"{e.key} ({e.error})" for e in result.envs if e.error is not None]
    if failed:
        notes.append(f"{len(failed)} env(s) failed during evaluation and are not scored: {'; '.join(failed)}.")
    if summary.scored < 4:
        notes.append("Fewer than 4 envs scored: the IQM is the plain mean.")
    return notes


def summary_dict(result: EvaluationResult, summary: Summary) -> dict[str, Any]:
    """Headline figures as JSON."""
    return {
        "name": result.name, "model": result.model, "dataset": result.dataset,
        "envs": summary.envs, "scored": summary.scored, "not_scored": summary.degenerate,
        **{f"at_least_{p}pct": summary.counts[p] for p in HEADLINE_PCT},
        "iqm": summary.iqm, "iqm_ci95": list(summary.iqm_ci) if summary.iqm_ci else None,
        "scores": {e.key: e.score for e in result.envs}, "eval_wall_s": result.wall_s,
    }


def _headline(summary: Summary) -> list[str]:
    ci = f" (95% CI {_pct(summary.iqm_ci[0])} – {_pct(summary.iqm_ci[1])})" if summary.iqm_ci else ""
    return [
        f"Envs evaluated: **{summary.envs}** (scored: {summary.scored})",
        *[f"Envs at ≥ {p}% of reference: **{summary.counts[p]}** of {summary.envs}" for p in HEADLINE_PCT],
        f"IQM of normalized scores: **{_pct(summary.iqm)}**{ci} (bootstrap over envs, 2000 resamples, seed 0)",
    ]


def render_markdown(result: EvaluationResult, summary: Summary, png_name: str = "threshold.png") -> str:
    """The report as Markdown."""
    parts = [
        f"# LDM evaluation report — {result.name}",
        f"Model `{result.model}` · dataset `{result.dataset}` · evaluated {result.created} "
        f"({result.wall_s:.0f} s)",
        "## Headline", "\n".join(f"- {h}" for h in _headline(summary)),
        "## Performance-threshold curve", f"![threshold curve]({png_name})",
        "Number of envs whose normalized score is at least x% of reference (data: `threshold.csv`).",
        "## Per library", library_table(result).markdown(),
        "## Per environment", env_table(result).markdown(),
        "## Notes", "\n".join(f"- {n}" for n in _notes(result, summary)),
    ]
    return "\n\n".join(parts) + "\n"


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}"
        "th{background:#f3f3f3}img{max-width:100%}code{background:#f3f3f3;padding:1px 4px}")


def _md_inline(text: str) -> str:
    """HTML of a line using only **bold** and `code` (all the Markdown the report's sentences use)."""
    out, bold, code = [], False, False
    for ch in html.escape(text, quote=False).replace("**", "\0"):
        if ch == "\0":
            out.append("</b>" if bold else "<b>")
            bold = not bold
        elif ch == "`":
            out.append("</code>" if code else "<code>")
            code = not code
        else:
            out.append(ch)
    return "".join(out)


def render_html(result: EvaluationResult, summary: Summary, png: bytes) -> str:
    """The report as one self-contained HTML page (PNG inlined)."""
    img = base64.b64encode(png).decode()
    li = lambda items: "<ul>" + "".join(f"<li>{_md_inline(i)}</li>" for i in items) + "</ul>"  # noqa: E731
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>LDM report — {html.escape(result.name)}</title>"
        f"<style>{_CSS}</style></head><body>"
        f"<h1>LDM evaluation report — {html.escape(result.name)}</h1>"
        f"<p>Model <code>{html.escape(result.model)}</code> · dataset <code>{html.escape(result.dataset)}</code>"
        f" · evaluated {html.escape(result.created)} ({result.wall_s:.0f} s)</p>"
        f"<h2>Headline</h2>{li(_headline(summary))}"
        f"<h2>Performance-threshold curve</h2><img alt='threshold curve' src='data:image/png;base64,{img}'>"
        f"<h2>Per library</h2>{library_table(result).html()}"
        f"<h2>Per environment</h2>{env_table(result).html()}"
        f"<h2>Notes</h2>{li(_notes(result, summary))}</body></html>"
    )


def write_report(store: Store, result: EvaluationResult) -> dict[str, str]:
    """Write every report file of `result` to `store`; returns {file name: URI}."""
    summary = summarize(result.scores)
    png = plot_curves({result.name: summary.curve}, summary.scored,
                      f"{result.name}: {summary.counts[80]}/{summary.scored} envs ≥ 80%, "
                      f"{summary.counts[100]}/{summary.scored} ≥ 100%")
    prefix = report_prefix(result.name)
    files: dict[str, bytes] = {
        "threshold.png": png,
        "threshold.csv": curves_csv({result.name: summary.curve}).encode(),
        "scores.csv": scores_csv(result).encode(),
        "report.md": render_markdown(result, summary).encode(),
        "report.html": render_html(result, summary, png).encode(),
    }
    for name, data in files.items():
        store.put_bytes(prefix + name, data)
    store.put_json(prefix + "summary.json", summary_dict(result, summary))
    return {name: store.url(prefix + name) for name in [*files, "summary.json"]}


def compare(store: Store, results: Sequence[EvaluationResult], name: str = "compare") -> dict[str, str]:
    """Overlay the threshold curves of several evaluations; writes compare/<name>.{png,csv,md} to `store`."""
    if len(results) < 2:
        raise ValueError("compare needs at least two evaluations")
    summaries = {r.name: summarize(r.scores) for r in results}
    if len(summaries) != len(results):
        raise ValueError("compare needs evaluations with distinct names")
    curves = {n: s.curve for n, s in summaries.items()}
    total = max(s.scored for s in summaries.values())
    png = plot_curves(curves, total, "Performance-threshold curves")
    table = Table(
        ["model", "envs scored"] + [f"≥ {p}%" for p in HEADLINE_PCT] + ["IQM", "IQM 95% CI"],
        [[n, str(s.scored)] + [str(s.counts[p]) for p in HEADLINE_PCT] + [
            _pct(s.iqm), f"{_pct(s.iqm_ci[0])} – {_pct(s.iqm_ci[1])}" if s.iqm_ci else "—"]
         for n, s in summaries.items()],
    )
    md = "\n\n".join([f"# LDM comparison — {name}", f"![threshold curves]({name}.png)", table.markdown(),
                      "Models: " + ", ".join(f"`{r.name}` = `{r.model}`" for r in results)]) + "\n"
    prefix = "compare/"
    store.put_bytes(prefix + f"{name}.png", png)
    store.put_bytes(prefix + f"{name}.csv", curves_csv(curves).encode())
    store.put_bytes(prefix + f"{name}.md", md.encode())
    return {f: store.url(prefix + f) for f in (f"{name}.md", f"{name}.png", f"{name}.csv")}
