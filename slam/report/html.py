"""report.html of a results folder, and a side-by-side comparison of several runs.

The pages are self-contained (images embedded as base64 PNG, inline CSS, no scripts, no network),
so they open offline and can be moved or mailed on their own.
"""
from __future__ import annotations

import base64
import html
import logging
from datetime import datetime
from pathlib import Path

from slam.evaluation.loops import WRONG_LOOP_DEG, WRONG_LOOP_M
from slam.report.data import PLOTS, RunFiles, load_run, write_plots

logger = logging.getLogger(__name__)

CSS = """body{font-family:sans-serif;margin:16px;color:#222}h1{font-size:20px}h2{font-size:16px;margin-top:22px}
table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}
th{background:#e8eef6}td.k,th.k{text-align:left}tr.rej td{background:#fbe3e3}tr.acc td{background:#e3f5e3}
.plots{display:flex;flex-wrap:wrap;gap:8px}.plots img{border:1px solid #ccc}pre{background:#f4f4f4;
padding:8px;font-size:11px}.loops{max-height:480px;overflow:auto;display:inline-block}"""

# (label, path in metrics.json, format): the rows of the metrics table
METRIC_ROWS = [
    ("scans", ("num_scans",), "{}"), ("keyframes", ("num_keyframes",), "{}"),
    ("skipped scans", ("skipped_scans",), "{}"),
    ("ATE before (odometry), m", ("trajectory", "before", "ate_rmse_m"), "{:.3f}"),
    ("ATE after, m", ("trajectory", "after", "ate_rmse_m"), "{:.3f}"),
    ("ATE max after, m", ("trajectory", "after", "ate_max_m"), "{:.3f}"),
    ("RPE before, m", ("trajectory", "before", "rpe_trans_m"), "{:.3f}"),
    ("RPE after, m", ("trajectory", "after", "rpe_trans_m"), "{:.3f}"),
    ("KITTI t_err before, %", ("trajectory", "before", "kitti_t_err_pct"), "{:.2f}"),
    ("KITTI t_err after, %", ("trajectory", "after", "kitti_t_err_pct"), "{:.2f}"),
    ("ground-truth path, m", ("trajectory", "gt_path_length_m"), "{:.0f}"),
    ("loops verified", ("loops", "verified"), "{}"), ("loops accepted", ("loops", "accepted"), "{}"),
    ("loops rejected", ("loops", "rejected"), "{}"),
    (f"wrong loops (> {WRONG_LOOP_M:g} m / {WRONG_LOOP_DEG:g} deg)", ("loops", "wrong"), "{}"),
    ("retrieval F1max", ("loops", "retrieval", "f1_max"), "{:.3f}"),
    ("retrieval precision at F1max", ("loops", "retrieval", "precision_at_f1_max"), "{:.3f}"),
    ("retrieval recall at F1max", ("loops", "retrieval", "recall_at_f1_max"), "{:.3f}"),
    ("scans/s", ("fps",), "{:.2f}"), ("peak memory, MB", ("peak_memory_mb",), "{:.0f}"),
]
LOOP_FIELDS = ["query", "match", "distance", "fitness", "rmse", "overlap", "accepted", "reason"]


def _get(metrics: dict, path: tuple[str, ...]):
    for key in path:
        if not isinstance(metrics, dict) or metrics.get(key) is None:
            return None
        metrics = metrics[key]
    return metrics


def _cell(metrics: dict, path: tuple[str, ...], fmt: str) -> str:
    value = _get(metrics, path)
    return "-" if value is None else fmt.format(value)


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _plots(run: RunFiles, replot: bool) -> dict[str, Path]:
    """The folder's plots: drawn now when asked or missing; a plot that fails is left out, logged."""
    present = {k: run.folder / f for k, f in PLOTS.items() if (run.folder / f).is_file()}
    if replot or not present:
        try:
            present = write_plots(run)
        except Exception as e:  # a broken plot must not cost the report
            logger.warning("%s: plots failed (%s)", run.folder, e)
    return present


def _metrics_table(runs: list[RunFiles]) -> str:
    head = "".join(f"<th>{html.escape(r.folder.name)}<br>{html.escape(r.descriptor)}"
                   + ("<br><b>oracle labels</b>" if r.metrics.get("oracle") else "") + "</th>" for r in runs)
    rows = "".join(f'<tr><td class="k">{html.escape(label)}</td>'
                   + "".join(f"<td>{_cell(r.metrics, path, fmt)}</td>" for r in runs) + "</tr>"
                   for label, path, fmt in METRIC_ROWS)
    return f'<table id="metrics"><tr><th class="k">metric</th>{head}</tr>{rows}</table>'


def _loop_table(run: RunFiles) -> str:
    if not run.loops:
        return "<p>no verified loop candidates</p>"
    head = "".join(f"<th>{f}</th>" for f in LOOP_FIELDS)
    body = "".join(f'<tr class="{"acc" if r.get("accepted") == "1" else "rej"}">'
                   + "".join(f'<td{" class=k" if f == "reason" else ""}>{html.escape(str(r.get(f, "")))}</td>'
                             for f in LOOP_FIELDS) + "</tr>" for r in run.loops)
    return f'<div class="loops"><table id="loops"><tr>{head}</tr>{body}</table></div>'


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{body}"
            f"<p><small>pse-slam report, {datetime.now():%Y-%m-%d %H:%M}</small></p></body></html>")


def write_report(folder: Path, gt_file: Path | None = None, replot: bool = False) -> Path:
    """FOLDER/report.html: metrics, plots (drawn when missing or `replot`), loop table, config used."""
    run = load_run(folder, gt_file)
    plots = _plots(run, replot or gt_file is not None)
    images = "".join(_img(p, k) for k, p in plots.items())
    protocol = _get(run.metrics, ("loops", "protocol")) or ""
    oracle = "".join(f'<p class="oracle"><b>Oracle input:</b> {html.escape(o)}</p>' for o in run.metrics.get("oracle", []))
    body = (f"{oracle}<h2>Metrics</h2>{_metrics_table([run])}<p><small>{html.escape(protocol)}</small></p>"
            f'<h2>Plots</h2><div class="plots">{images}</div>'
            f"<h2>Loops ({len(run.loops)} verified candidates; query/match are scan indices)</h2>{_loop_table(run)}"
            f"<h2>Config used</h2><pre>{html.escape(run.config_text)}</pre>")
    out = run.folder / "report.html"
    out.write_text(_page(f"pse-slam run {run.folder.name}", body), encoding="utf-8")
    return out


def write_comparison(folders: list[Path], output: Path, replot: bool = False) -> Path:
    """One page comparing runs side by side: a metrics column per run, each plot kind in a row."""
    runs = [load_run(f) for f in folders]
    plots = [_plots(r, replot) for r in runs]
    rows = "".join(f"<h2>{kind}</h2><div class='plots'>" + "".join(
        _img(p[kind], f"{r.folder.name} {kind}") for r, p in zip(runs, plots) if kind in p) + "</div>"
        for kind in PLOTS)
    configs = "".join(f"<h2>Config: {html.escape(r.folder.name)}</h2><pre>{html.escape(r.config_text)}</pre>"
                      for r in runs)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(_page(f"pse-slam: {len(runs)} runs compared", f"<h2>Metrics</h2>{_metrics_table(runs)}"
                            f"{rows}{configs}"), encoding="utf-8")
    return output
