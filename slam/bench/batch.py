"""`pse-slam batch`: many sequences x config sweeps, run in parallel on Dask, one comparison table.

Each job is one `run_sequence` into its own results folder OUTPUT/<job name>; a job whose folder
already holds metrics.json is not run again (resume by re-running the same command). The jobs go
to a Dask `distributed` LocalCluster of worker processes, or to an existing scheduler (`address`).
"""
from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

logger = logging.getLogger(__name__)

COLUMNS = ("job", "data", "sequence", "overrides", "status", "scans", "keyframes", "loops_accepted",
           "loops_rejected", "wrong_loops", "ate_before_m", "ate_after_m", "fps", "peak_memory_mb", "folder")


@dataclass(frozen=True)
class Job:
    """One run: a dataset (root, reader, sequence), config file + dotted overrides, its own folder."""

    name: str
    data: str
    dataloader: str
    sequence: str | None
    folder: str
    config: str | None = None
    overrides: dict = field(default_factory=dict)
    max_scans: int | None = None


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", text).strip("-") or "job"


def split_data(entry: str, sequences: list[str] | None) -> list[tuple[str, str | None]]:
    """'ROOT' or 'ROOT:SEQ' -> [(root, seq)]: the entry's own sequence, else each of `sequences`
    (or None). A colon counts only when what follows it is a plain name (no '/')."""
    root, sep, seq = entry.rpartition(":")
    if sep and root and seq and "/" not in seq:
        return [(root, seq)]
    return [(entry, s) for s in (sequences or [None])]


def make_jobs(data: list[str], output: Path, dataloader: str = "kitti", sequences: list[str] | None = None,
              sweep: list[dict] | None = None, config: Path | None = None,
              max_scans: int | None = None) -> list[Job]:
    """Every (dataset, sequence) x every override set of `sweep` (from slam.bench.overrides.sweep)."""
    jobs, seen = [], set()
    for entry in data:
        for root, seq in split_data(entry, sequences):
            for overrides in sweep or [{}]:
                parts = [Path(root).name or root] + ([seq] if seq else [])
                parts += [f"{k.rsplit('.', 1)[-1]}={v}" for k, v in overrides.items()]
                name = _slug("_".join(parts))
                base, k = name, 1
                while name in seen:
                    k += 1
                    name = f"{base}_{k}"
                seen.add(name)
                jobs.append(Job(name, str(root), dataloader, seq, str(Path(output) / name),
                                None if config is None else str(config), dict(overrides), max_scans))
    return jobs


def is_done(job: Job) -> bool:
    return (Path(job.folder) / "metrics.json").is_file()


def run_job(job: Job) -> dict:
    """Run one job (in a worker process) unless it is done; its table row. A failing job gives a
    row whose status says why, never an exception that stops the batch."""
    from slam.errors import SlamError

    if is_done(job):
        return job_row(job, "done before")
    try:
        from slam.datasets import get_dataset
        from slam.bench.overrides import load_with_overrides
        from slam.runner import run_sequence

        cfg = load_with_overrides(None if job.config is None else Path(job.config), job.overrides)
        dataset = get_dataset(job.dataloader, Path(job.data), sequence=job.sequence)
        run_sequence(dataset, cfg, Path(job.folder), progress=False, max_scans=job.max_scans)
    except SlamError as e:
        return job_row(job, f"failed: {e}")
    return job_row(job, "ran")


def job_row(job: Job, status: str) -> dict:
    """The table row of a job from its metrics.json (empty cells when it has none)."""
    import json

    row = {c: None for c in COLUMNS}
    row.update(job=job.name, data=job.data, sequence=job.sequence, status=status, folder=job.folder,
               overrides=" ".join(f"{k}={v}" for k, v in job.overrides.items()))
    path = Path(job.folder) / "metrics.json"
    if not path.is_file():
        return row
    m = json.loads(path.read_text())
    traj = m.get("trajectory") or {}
    loops = m.get("loops") or {}
    row.update(scans=m.get("num_scans"), keyframes=m.get("num_keyframes"), loops_accepted=loops.get("accepted"),
               loops_rejected=loops.get("rejected"), wrong_loops=loops.get("wrong"), fps=m.get("fps"),
               peak_memory_mb=m.get("peak_memory_mb"),
               ate_before_m=(traj.get("before") or {}).get("ate_rmse_m"),
               ate_after_m=(traj.get("after") or {}).get("ate_rmse_m"))
    return row


def _client(address: str | None, workers: int):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        from slam.errors import DependencyError

        raise DependencyError("pse-slam batch needs Dask distributed: pip install distributed") from None
    if address:
        return Client(address), None
    # one thread per worker process: SLAM holds the GIL; no memory limit, the nanny would kill big runs
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, memory_limit=0,
                           dashboard_address=None)
    return Client(cluster), cluster


def run_batch(jobs: list[Job], csv_path: Path, address: str | None = None, workers: int | None = None,
              on_row=None) -> list[dict]:
    """Run the jobs not done yet on Dask, write one row per job (in job order) to csv_path.
    on_row(row) is called as each job finishes. Returns the rows."""
    import os

    rows = {j.name: job_row(j, "done before") for j in jobs if is_done(j)}
    pending = [j for j in jobs if j.name not in rows]
    if pending:
        workers = max(1, min(workers or os.cpu_count() or 1, len(pending)))
        client, cluster = _client(address, workers)
        try:
            from distributed import as_completed

            futures = dict(zip(client.map(run_job, pending, pure=False), pending))
            for future in as_completed(list(futures)):
                try:
                    row = future.result()
                except Exception as e:  # a crash in one job (a bug, a killed worker) must not lose the others
                    logger.error("job %s crashed: %r", futures[future].name, e)
                    row = job_row(futures[future], f"crashed: {e!r}")
                rows[row["job"]] = row
                if on_row is not None:
                    on_row(row)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[j.name] for j in jobs]
    write_csv(ordered, csv_path)
    return ordered


def write_csv(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
