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
from typing import Any, cast

from ldm_core.autorl.tblogs import training_logs
from ldm_core.evaluate.result import EnvResult, EvaluationResult, report_prefix
from ldm_core.evaluate.scores import HEADLINE_PCT, THRESHOLDS_PCT, Summary, summarize
from ldm_core.layout import compare_key
from ldm_core.storage import Store

DIAGNOSIS_RULE = (
    "Teacher = the anchor run's final SB3 policy (kept with the run). Agreement = share of steps where the "
    "model's action equals the teacher's (categorical exactly, continuous within 5% of the range): on the "
    "teacher's own protocol rollouts (held out, never in the dataset) and on the states the model itself visits "
    "(teacher queried there). Top class = share of the most frequent class; edge bins = share of continuous "
    "actions at a bound."
)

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
    """A header and rows of cells, rendered to Markdown (the HTML page is converted from that Markdown)."""

    header: list[str]
    rows: list[list[str]]

    def markdown(self) -> str:
        """GitHub-flavoured Markdown table."""
        lines = ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in self.rows]
        return "\n".join(lines)


def env_table(result: EvaluationResult) -> Table:
    """Per env: library, env, LDM mean return, poor, reference, normalised score, anchor run, note."""
    rows = []
    for e in sorted(result.envs, key=lambda e: (e.library, e.env_id)):
        note = e.error or ("reference == poor: not scored" if e.anchors.degenerate else "")
        if e.beats_weak_reference:
            note = (note + "; " if note else "") + "beats a weak reference"
        flat = [r for ro in e.episode_returns for r in ro]
        rows.append(
            [
                e.library,
                e.env_id,
                _fmt(e.mean_return),
                str(len(flat)),
                _fmt(e.poor),
                _fmt(e.reference),
                _pct(e.score),
                _fmt(e.diagnosis.teacher_return if e.diagnosis else None),
                _pct(e.teacher_score),
                _fmt(e.random_return),
                _fmt(e.reward_threshold),
                _pct(e.threshold_score),
                e.anchor_candidate or "",
                note,
            ]
        )
    return Table(
        [
            "library",
            "env",
            "LDM return",
            "episodes",
            "poor",
            "reference",
            "normalized",
            "teacher",
            "vs teacher",
            "random",
            "threshold",
            "vs threshold",
            "anchor candidate",
            "note",
        ],
        rows,
    )


def diagnosis_table(result: EvaluationResult) -> Table:
    """Per env with a teacher: its return, the model's agreement with it on its states and on the model's own,
    how degenerate the actions are, and a hint at which part fails."""
    rows = []
    for e in sorted(result.envs, key=lambda e: (e.library, e.env_id)):
        d = e.diagnosis
        if d is None:
            continue
        rows.append(
            [
                e.key,
                _fmt(d.teacher_return),
                d.teacher_source,
                _pct(d.agreement_teacher_states),
                _pct(d.agreement_model_states),
                _pct(d.model_top_class_fraction),
                _pct(d.model_edge_fraction),
                _pct(d.teacher_top_class_fraction),
                d.hint,
            ]
        )
    return Table(
        [
            "env",
            "teacher return",
            "teacher from",
            "agree (teacher states)",
            "agree (model states)",
            "model top class",
            "model edge bins",
            "teacher top class",
            "hint",
        ],
        rows,
    )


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
        rows.append(
            [lib, str(s.envs), str(s.scored)] + [str(s.counts[p]) for p in HEADLINE_PCT] + [_pct(s.iqm), _pct(mean)]
        )
    return Table(["library", "envs", "scored"] + [f"≥ {p}%" for p in HEADLINE_PCT] + ["IQM", "mean"], rows)


def plot_curves(curves: dict[str, list[int]], total: int, title: str) -> bytes:
    """PNG of one or more threshold curves (#envs ≥ x% of reference over x = 0..150%)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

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
    # the default major locator is an AutoLocator, a MaxNLocator: keep its tick choice, integers only
    cast(MaxNLocator, ax.yaxis.get_major_locator()).set_params(integer=True)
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
    w.writerow(
        [
            "library",
            "env_id",
            "mean_return",
            "episodes",
            "poor",
            "reference",
            "normalized",
            "anchor_run",
            "anchor_candidate",
            "runs_on_env",
            "error",
            "teacher_return",
            "teacher_normalized",
            "agreement_teacher_states",
            "agreement_model_states",
            "model_top_class",
            "model_edge_bins",
            "random_return",
            "reward_threshold",
            "threshold_normalized",
        ]
    )
    for e in result.envs:
        d = e.diagnosis
        w.writerow(
            [
                e.library,
                e.env_id,
                e.mean_return,
                sum(len(r) for r in e.episode_returns),
                e.poor,
                e.reference,
                e.score,
                e.anchor_run,
                e.anchor_candidate,
                e.runs_on_env,
                e.error or "",
            ]
            + (
                [
                    d.teacher_return,
                    e.teacher_score,
                    d.agreement_teacher_states,
                    d.agreement_model_states,
                    d.model_top_class_fraction,
                    d.model_edge_fraction,
                ]
                if d
                else [None] * 6
            )
            + [e.random_return, e.reward_threshold, e.threshold_score]
        )
    return buf.getvalue()


def _notes(result: EvaluationResult, summary: Summary) -> list[str]:
    notes = [
        f"Protocol: {result.rollouts} fresh rollouts × {result.episodes} episodes per env; context empty at the "
        "start of each rollout and kept across its episodes; deterministic argmax under the action-space mask"
        + (f"; episodes capped at {result.max_steps_per_episode} steps" if result.max_steps_per_episode else "")
        + ".",
        f"Normalized score = (LDM mean return − poor) / (reference − poor). {ANCHOR_RULE}",
        'Teacher-normalised score ("vs teacher") = (LDM mean return − poor) / (teacher − poor), the teacher '
        "being the anchor run's final deterministic policy — the one that relabelled the data — run by this same "
        "protocol (stored with the run when the protocols match): how much of its teacher the model recovers. "
        "The paper's score can pass 100% when the training curve's last 10% is below what the final policy does.",
        'Threshold-normalised score ("vs threshold") = (LDM mean return − random) / (threshold − random): the '
        "env's registered reward_threshold (the return Gymnasium says solves it) and a uniformly random policy "
        "measured by this protocol — anchored outside the pipeline, so a degenerate reference cannot inflate it. "
        'An env at ≥ 100% of reference but < 50% of its threshold is flagged "beats a weak reference".',
    ]
    missing = [e.key for e in result.envs if e.diagnosis is None or e.diagnosis.teacher_return is None]
    if missing:
        notes.append(
            f"{len(missing)} env(s) without a teacher return (no saved policy, or its rollouts failed): "
            f"no teacher-normalised score: {', '.join(missing)}."
        )
    below = [
        e.key
        for e in result.envs
        if e.diagnosis is not None and e.diagnosis.teacher_return is not None and e.diagnosis.teacher_return <= e.poor
    ]
    if below:
        notes.append(
            f"{len(below)} env(s) whose teacher does no better than the poor anchor: no teacher-normalised "
            f"score: {', '.join(below)}."
        )
    weak = [e.key for e in result.envs if e.beats_weak_reference]
    if weak:
        notes.append(
            f"{len(weak)} env(s) beat a weak reference (≥ 100% of it, < 50% of the threshold): {', '.join(weak)}."
        )
    degenerate = [e.key for e in result.envs if e.error is None and e.anchors.degenerate]
    if degenerate:
        notes.append(
            f"{len(degenerate)} env(s) with reference == poor are listed but not scored (the ratio is "
            f"undefined) and left out of the curve, counts and IQM: {', '.join(degenerate)}."
        )
    failed = [f"{e.key} ({e.error})" for e in result.envs if e.error is not None]
    if failed:
        notes.append(f"{len(failed)} env(s) failed during evaluation and are not scored: {'; '.join(failed)}.")
    if summary.scored < 4:
        notes.append("Fewer than 4 envs scored: the IQM is the plain mean.")
    return notes


def summary_dict(
    result: EvaluationResult, summary: Summary, teacher: Summary | None = None, threshold: Summary | None = None
) -> dict[str, Any]:
    """Headline figures as JSON (`teacher`, `threshold`: the summaries of the teacher- and threshold-normalised
    scores)."""
    teacher = teacher or summarize(result.teacher_scores)
    threshold = threshold or summarize(result.threshold_scores)
    return {
        "name": result.name,
        "model": result.model,
        "dataset": result.dataset,
        "envs": summary.envs,
        "scored": summary.scored,
        "not_scored": summary.degenerate,
        **{f"at_least_{p}pct": summary.counts[p] for p in HEADLINE_PCT},
        "iqm": summary.iqm,
        "iqm_ci95": list(summary.iqm_ci) if summary.iqm_ci else None,
        "scores": {e.key: e.score for e in result.envs},
        "eval_wall_s": result.wall_s,
        "teacher_scored": teacher.scored,
        **{f"teacher_at_least_{p}pct": teacher.counts[p] for p in HEADLINE_PCT},
        "teacher_iqm": teacher.iqm,
        "teacher_iqm_ci95": list(teacher.iqm_ci) if teacher.iqm_ci else None,
        "teacher_scores": {e.key: e.teacher_score for e in result.envs},
        "threshold_scored": threshold.scored,
        "threshold_iqm": threshold.iqm,
        "threshold_scores": {e.key: e.threshold_score for e in result.envs},
        "beats_weak_reference": [e.key for e in result.envs if e.beats_weak_reference],
    }


def _ci(summary: Summary) -> str:
    return f" (95% CI {_pct(summary.iqm_ci[0])} – {_pct(summary.iqm_ci[1])})" if summary.iqm_ci else ""


def _headline(summary: Summary, teacher: Summary, threshold: Summary) -> list[str]:
    scored = (
        []
        if not threshold.scored
        else [
            f"IQM of threshold-normalised scores: **{_pct(threshold.iqm)}**{_ci(threshold)} over {threshold.scored} "
            "env(s) with a registered reward threshold"
        ]
    )
    return [
        f"Envs evaluated: **{summary.envs}** (scored: {summary.scored})",
        *[f"Envs at ≥ {p}% of reference: **{summary.counts[p]}** of {summary.envs}" for p in HEADLINE_PCT],
        f"IQM of normalized scores: **{_pct(summary.iqm)}**{_ci(summary)} (bootstrap over envs, 2000 resamples, "
        "seed 0)",
        f"IQM of teacher-normalised scores: **{_pct(teacher.iqm)}**{_ci(teacher)} over {teacher.scored} env(s) "
        f"with a teacher; at ≥ 80% of their teacher: **{teacher.counts[80]}**",
        *scored,
    ]


def render_markdown(
    result: EvaluationResult,
    summary: Summary,
    png_name: str = "threshold.png",
    teacher: Summary | None = None,
    logs: Sequence[str] = (),
    threshold: Summary | None = None,
) -> str:
    """The report as Markdown (`png_name`: where the curve image is; the HTML page passes it inlined; `logs`: the
    TensorBoard logs behind it, `ldm_core.autorl.tblogs.training_logs`)."""
    teacher = teacher or summarize(result.teacher_scores)
    threshold = threshold or summarize(result.threshold_scores)
    diagnosis = diagnosis_table(result)
    parts = [
        f"# LDM evaluation report — {result.name}",
        f"Model `{result.model}` · dataset `{result.dataset}` · evaluated {result.created} ({result.wall_s:.0f} s)",
        "## Headline",
        "\n".join(f"- {h}" for h in _headline(summary, teacher, threshold)),
        "## Performance-threshold curve",
        f"![threshold curve]({png_name})",
        "Number of envs whose normalized score is at least x% of reference (data: `threshold.csv`).",
        "## Per library",
        library_table(result).markdown(),
        "## Per environment",
        env_table(result).markdown(),
        *(["## Diagnosis: model vs teacher", DIAGNOSIS_RULE, diagnosis.markdown()] if diagnosis.rows else []),
        *(["## Training logs (TensorBoard)", "\n".join(f"- {link}" for link in logs)] if logs else []),
        "## Notes",
        "\n".join(f"- {n}" for n in _notes(result, summary)),
    ]
    return "\n\n".join(parts) + "\n"


_CSS = (
    "body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}"
    "th{background:#f3f3f3}img{max-width:100%}code{background:#f3f3f3;padding:1px 4px}"
)


def render_html(
    result: EvaluationResult,
    summary: Summary,
    png: bytes,
    teacher: Summary | None = None,
    logs: Sequence[str] = (),
    threshold: Summary | None = None,
) -> str:
    """The report as one self-contained HTML page: the Markdown report (PNG inlined) converted by `markdown`."""
    import markdown

    img = "data:image/png;base64," + base64.b64encode(png).decode()
    body = markdown.markdown(render_markdown(result, summary, img, teacher, logs, threshold), extensions=["tables"])
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>LDM report — {html.escape(result.name)}"
        f"</title><style>{_CSS}</style></head><body>{body}</body></html>"
    )


def write_report(store: Store, result: EvaluationResult) -> dict[str, str]:
    """Write every report file of `result` to `store`; returns {file name: URI}."""
    summary, teacher = summarize(result.scores), summarize(result.teacher_scores)
    threshold = summarize(result.threshold_scores)
    png = plot_curves(
        {result.name: summary.curve},
        summary.scored,
        f"{result.name}: {summary.counts[80]}/{summary.scored} envs ≥ 80%, "
        f"{summary.counts[100]}/{summary.scored} ≥ 100%",
    )
    prefix = report_prefix(result.name)
    logs = training_logs(store, sorted({e.anchor_run for e in result.envs if e.anchor_run}), result.dataset)
    files: dict[str, bytes] = {
        "threshold.png": png,
        "threshold.csv": curves_csv({result.name: summary.curve}).encode(),
        "scores.csv": scores_csv(result).encode(),
        "report.md": render_markdown(result, summary, teacher=teacher, logs=logs, threshold=threshold).encode(),
        "report.html": render_html(result, summary, png, teacher, logs, threshold).encode(),
    }
    for name, data in files.items():
        store.put_bytes(prefix + name, data)
    store.put_json(prefix + "summary.json", summary_dict(result, summary, teacher, threshold))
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
        [
            [n, str(s.scored)]
            + [str(s.counts[p]) for p in HEADLINE_PCT]
            + [_pct(s.iqm), f"{_pct(s.iqm_ci[0])} – {_pct(s.iqm_ci[1])}" if s.iqm_ci else "—"]
            for n, s in summaries.items()
        ],
    )
    md = (
        "\n\n".join(
            [
                f"# LDM comparison — {name}",
                f"![threshold curves]({name}.png)",
                table.markdown(),
                "Models: " + ", ".join(f"`{r.name}` = `{r.model}`" for r in results),
            ]
        )
        + "\n"
    )
    store.put_bytes(compare_key(name, "png"), png)
    store.put_bytes(compare_key(name, "csv"), curves_csv(curves).encode())
    store.put_bytes(compare_key(name, "md"), md.encode())
    return {f"{name}.{ext}": store.url(compare_key(name, ext)) for ext in ("md", "png", "csv")}
