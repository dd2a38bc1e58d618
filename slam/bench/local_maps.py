"""`pse-slam bench slam`: the same sequence run once per local-map kind, side by side.

Each kind writes a full results folder under OUTPUT/<kind> (the run's own outputs, resumable
per kind: a kind whose folder holds metrics.json made with the same config is not run again);
the comparison goes to OUTPUT/comparison.csv and comparison.json.
"""
from __future__ import annotations

import csv
import json
import logging
from pathlib import Path
from typing import Callable

import yaml

from slam.config import SlamConfig, dump_config

logger = logging.getLogger(__name__)
COLUMNS = ("local_map", "ate_before_m", "ate_after_m", "loops_accepted", "loops_rejected", "loops_wrong",
           "retrieval_f1_max", "fps", "peak_memory_mb", "local_map_ms")


def compare_local_maps(make_dataset: Callable, config: SlamConfig, kinds: list[str], output: Path,
                       progress: bool = True, max_scans: int | None = None) -> list[dict]:
    """Run SLAM on make_dataset() once per kind in `kinds`; one row per kind (see COLUMNS)."""
    from slam.runner import run_sequence

    output = Path(output)
    rows = []
    for kind in kinds:
        cfg = config.model_copy(deep=True)
        cfg.local_map.kind = kind
        folder = output / kind
        metrics = _reusable(folder, cfg)
        if metrics is None:
            logger.info("local map %s: running into %s", kind, folder)
            metrics = run_sequence(make_dataset(), cfg, folder, progress=progress, max_scans=max_scans).metrics
        else:
            logger.info("local map %s: reusing %s", kind, folder)
        rows.append(_row(kind, metrics))
    output.mkdir(parents=True, exist_ok=True)
    with open(output / "comparison.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (output / "comparison.json").write_text(json.dumps(rows, indent=2))
    return rows


def _reusable(folder: Path, cfg: SlamConfig) -> dict | None:
    metrics, saved = folder / "metrics.json", folder / "config.yaml"
    if not (metrics.is_file() and saved.is_file()):
        return None
    if _relevant(yaml.safe_load(saved.read_text())) != _relevant(yaml.safe_load(dump_config(cfg))):
        logger.warning("%s was run with another config: running it again", folder)
        return None
    return json.loads(metrics.read_text())


def _relevant(config: dict) -> dict:
    """The config without the DOM's settings when the kind is not dom (they do not shape the run)."""
    lm = dict(config.get("local_map") or {})
    if lm.get("kind") != "dom":
        lm.pop("dom", None)
    return {**config, "local_map": lm}


def _row(kind: str, m: dict) -> dict:
    traj, loops = m.get("trajectory") or {}, m.get("loops") or {}
    timing = (m.get("timing") or {}).get("local_map") or {}
    return {"local_map": kind,
            "ate_before_m": traj.get("before", {}).get("ate_rmse_m"),
            "ate_after_m": traj.get("after", {}).get("ate_rmse_m"),
            "loops_accepted": loops.get("accepted"), "loops_rejected": loops.get("rejected"),
            "loops_wrong": loops.get("wrong"),
            "retrieval_f1_max": (loops.get("retrieval") or {}).get("f1_max"),
            "fps": m.get("fps"), "peak_memory_mb": m.get("peak_memory_mb"),
            "local_map_ms": timing.get("mean_ms") if isinstance(timing, dict) else None}
