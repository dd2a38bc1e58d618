"""Is a loop's covariance the size of its error? NEES of the accepted loops against ground truth.

    python -m slam.bench.nees [--quick] [--worlds town:1,town:3,...] [--fit town:1,town:3]
                              [--worlds-dir /tmp/nees_worlds] [--runs-dir /tmp/nees_runs]
                              [--score RESULTS=WORLD ...] [--max-scans N] [-c CONFIG] [-o out.json]

Worlds are `kind:seed` (kind town, repeated, corridor or car_park: `pse-slam simulate --world`),
simulated into WORLDS_DIR/<kind><seed> when missing, or the path of a KITTI-layout world with
ground truth. Each is run with the default config (or --config) into RUNS_DIR/<world name>; a
folder that already holds a finished run of the same config and length is scored as it is.
`--score RESULTS=WORLD` scores a finished results folder of `pse-slam run` instead (any release
whose loops.csv has the `information` column, e.g. one made before this bench).

For each loop in the graph at the end (loops.csv `accepted`, not injected): the error of the
measured relative pose against ground truth, e = Log(T_measured^-1 T_true), rotation (rad) first
then translation (m), which is the residual of GTSAM's BetweenFactor at the true poses; and
NEES = e^T I e with I the loop's information in loops.csv, the matrix the pose graph's loop
factor uses. A covariance that matches the errors gives NEES ~ chi2(6): mean 6, median 5.35, 95 %
of the loops under 12.59. Per world: loops, mean and median NEES, the share within that bound,
the mean NEES of the rotation and of the translation block (3 dof each: mean 3), the RMS error and
the median predicted sigma per translation axis, and loops off ground truth by > 1 m or 5 deg.
For a run made before the checks and the graph shared one matrix (its config has
`consistency.loop_sigma_m`), `gate` is the mean NEES with the checks' matrix (ICP's covariance
plus that floor).

--fit WORLDS: the loop covariance model on those worlds' loops, with the run's floor kept: the
single `verification.covariance_inflation` k that makes their mean NEES 6, and the model the
verifier uses, k (s / covariance_reference_m)^b with s the registration covariance's translation
sigma (`verifier.inflation_factor`): b of the greatest Gaussian likelihood, then k for mean NEES 6
(`fit_inflation_model`). Each loop's registration covariance (`verifier.registration_covariance`)
comes back from loops.csv by undoing the run's inflation (`unscale`), so the fit needs runs made
with the metric covariance (config keys covariance_inflation, covariance_floor_*).
Worlds not in --fit are the check worlds: fit on some, check on the others.

--quick: the first two worlds, their first 1000 scans (most of their revisits).

A second table scores the odometry edges between consecutive keyframes the same way
(`slam.bench.odometry_nees`: NEES with the graph's information and with the fixed model), and
fits `pose_graph.odometry_covariance_inflation` on the --fit worlds.
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.stats import chi2

from slam import geometry
from slam.evaluation.loops import within_loop_tolerance
from slam.results.writer import information_from_row, loop_pose_from_row

logger = logging.getLogger(__name__)

DEFAULT_WORLDS = "town:1,town:3,data/demo,town:5,repeated:2,corridor:4"
DEFAULT_FIT = "town:1,town:3"
QUICK_SCANS = 1000
BOUND_95 = float(chi2.ppf(0.95, 6))


@dataclass
class LoopError:
    """One accepted loop: its error against ground truth and the covariance the graph gave it."""

    query: int
    match: int
    error: np.ndarray  # (6,) Log(T_measured^-1 T_true), rotation (rad) first
    covariance: np.ndarray  # (6,6) inverse of loops.csv's information
    gate_covariance: np.ndarray | None = None  # the checks' matrix of an older run, where it differed

    @property
    def nees(self) -> float:
        return float(self.error @ np.linalg.solve(self.covariance, self.error))

    def block_nees(self, part: slice) -> float:
        return float(self.error[part] @ np.linalg.solve(self.covariance[part, part], self.error[part]))


def se3_error(T_measured: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(6,) Log(T_measured^-1 T_true), rotation first (GTSAM's Pose3 tangent order)."""
    omega, v = geometry.se3_log(geometry.inv(T_measured) @ T_true)
    return np.r_[omega, v]


def run_config(results: Path) -> dict:
    """The run's config.yaml as plain data (read as YAML: a run of another release may have keys
    this one does not know)."""
    return yaml.safe_load((results / "config.yaml").read_text()) or {}


def gate_floor(config: dict) -> np.ndarray | None:
    """The checks' floor of a run made before they shared the graph's matrix (None after)."""
    cons = config.get("consistency", {})
    if "loop_sigma_m" not in cons:
        return None
    return np.diag([np.radians(cons["loop_sigma_deg"]) ** 2] * 3 + [cons["loop_sigma_m"] ** 2] * 3)


def loop_errors(results: Path, gt_poses: np.ndarray) -> list[LoopError]:
    """The accepted, not injected loops of a results folder, scored against (N,4,4) sensor-frame
    ground truth (scan indices as in loops.csv)."""
    floor = gate_floor(run_config(results))
    out = []
    with open(results / "loops.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["accepted"] != "1" or row["reason"].startswith("injected"):
                continue
            q, m = int(row["query"]), int(row["match"])
            C = np.linalg.inv(information_from_row(row["information"]))
            C = 0.5 * (C + C.T)
            T_true = geometry.inv(gt_poses[m]) @ gt_poses[q]
            out.append(LoopError(q, m, se3_error(loop_pose_from_row(row), T_true), C,
                                 None if floor is None else C + floor))
    return out


def summarize(loops: list[LoopError]) -> dict:
    """The table's numbers for a set of loops."""
    if not loops:
        return {"loops": 0}
    nees = np.array([lp.nees for lp in loops])
    err = np.array([lp.error for lp in loops])
    sig_t = np.array([np.sqrt(np.trace(lp.covariance[3:, 3:]) / 3) for lp in loops])
    wrong = sum(not within_loop_tolerance(float(np.linalg.norm(e[3:])), float(np.degrees(np.linalg.norm(e[:3]))))
                for e in err)
    out = {"loops": len(loops), "mean": float(nees.mean()), "median": float(np.median(nees)),
           "within_95": float(np.mean(nees <= BOUND_95)),
           "mean_rot": float(np.mean([lp.block_nees(slice(0, 3)) for lp in loops])),
           "mean_trans": float(np.mean([lp.block_nees(slice(3, 6)) for lp in loops])),
           "rms_trans_axis_m": float(np.sqrt(np.mean(err[:, 3:] ** 2))),
           "median_sigma_trans_m": float(np.median(sig_t)),
           "rms_rot_axis_deg": float(np.degrees(np.sqrt(np.mean(err[:, :3] ** 2)))),
           "wrong": int(wrong)}
    if all(lp.gate_covariance is not None for lp in loops):
        out["gate_mean"] = float(np.mean([lp.error @ np.linalg.solve(lp.gate_covariance, lp.error) for lp in loops]))
    return out


def registration_covariances(results: Path, loops: list[LoopError]) -> list[np.ndarray]:
    """Each loop's registration covariance C, recovered from Sigma = scale (inflation(C) C + floor)
    with the run's config (`verifier.inflation_factor`; a run without the exponent had one
    inflation; scale: external_covariance_scale for a run on an external odometry, whose
    metrics.json names it, with its maps merged at that odometry's poses (no refine_maps), else 1)."""
    config = run_config(results)
    ver = config.get("verification", {})
    if "covariance_inflation" not in ver:
        raise SystemExit(f"{results}: not a run with the metric loop covariance (no verification.covariance_inflation)")
    floor = np.diag([np.radians(ver["covariance_floor_deg"]) ** 2] * 3 + [ver["covariance_floor_m"] ** 2] * 3)
    k, b = ver["covariance_inflation"], ver.get("covariance_inflation_exponent", 0.0)
    ref = ver.get("covariance_reference_m", 1.0)
    metrics = results / "metrics.json"
    external = metrics.exists() and "odometry" in json.loads(metrics.read_text())
    # runs from before refine_maps merged their maps at the external poses
    refined = config.get("odometry", {}).get("external", {}).get("refine_maps", False)
    scale = ver.get("external_covariance_scale", 1.0) if external and not refined else 1.0
    return [unscale(lp.covariance / scale - floor, k, b, ref) for lp in loops]


def unscale(D: np.ndarray, k: float, exponent: float, reference_m: float) -> np.ndarray:
    """C with inflation_factor(C, k, exponent, reference_m) C = D: the inflation depends on C's
    translation sigma s only, and D's is s_D = sqrt(k (s / ref)^b) s, so s = (s_D^2 ref^b / k)^(1 / (2 + b))."""
    from verification.verifier import inflation_factor, translation_sigma

    if exponent == 0:
        return D / k
    s = (translation_sigma(D) ** 2 * reference_m ** exponent / k) ** (1.0 / (2.0 + exponent))
    return D / inflation_factor(np.diag([0, 0, 0, s * s, s * s, s * s]), k, exponent, reference_m)


def fit_inflation(errors: list[np.ndarray], unit: list[np.ndarray], floor: np.ndarray, target: float = 6.0,
                  exponent: float = 0.0, reference_m: float = 1.0) -> float:
    """k with mean over loops of e^T (inflation_factor(C, k, exponent, reference_m) C + floor)^-1 e
    = target (C a loop's registration covariance); the mean falls as k grows, so bisect on log k."""
    from verification.verifier import inflation_factor

    shape = [inflation_factor(C, 1.0, exponent, reference_m) * C for C in unit]

    def mean_nees(k):
        return np.mean([e @ np.linalg.solve(k * C + floor, e) for e, C in zip(errors, shape)])
    lo, hi = 1e-3, 1e12
    if mean_nees(hi) > target:
        return hi
    for _ in range(200):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if mean_nees(mid) > target else (lo, mid)
    return float(np.sqrt(lo * hi))


def fit_inflation_model(errors: list[np.ndarray], unit: list[np.ndarray], floor: np.ndarray,
                        reference_m: float, target: float = 6.0) -> tuple[float, float]:
    """(k, exponent) of `verifier.inflation_factor`: the exponent of the greatest Gaussian
    likelihood of the errors (sum of e^T Sigma^-1 e + log det Sigma, Sigma = inflation C + floor,
    k free), then k with the mean NEES `target` at that exponent (as `fit_inflation`)."""
    from scipy.optimize import minimize

    from verification.verifier import translation_sigma

    log_s = np.log([translation_sigma(C) / reference_m for C in unit])

    def nll(p):
        log_k, b = p
        total = 0.0
        for e, C, ls in zip(errors, unit, log_s):
            S = np.exp(log_k + b * ls) * C + floor
            total += e @ np.linalg.solve(S, e) + np.linalg.slogdet(S)[1]
        return total

    k0 = fit_inflation(errors, unit, floor, target)
    b = float(minimize(nll, [np.log(k0), 0.0], method="Nelder-Mead",
                       options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 4000}).x[1])
    b = max(b, 0.0)
    return fit_inflation(errors, unit, floor, target, b, reference_m), b


def world_path(spec: str, worlds_dir: Path) -> tuple[str, Path, tuple[str, int] | None]:
    """(name, folder, (kind, seed) to simulate or None) of a `kind:seed` or a path."""
    if ":" in spec and not Path(spec).exists():
        kind, seed = spec.split(":")
        return f"{kind}{seed}", worlds_dir / f"{kind}{seed}", (kind, int(seed))
    path = Path(spec)
    return path.name, path, None


def ensure_world(folder: Path, sim: tuple[str, int] | None) -> None:
    if sim is None:
        if not (folder / "poses").is_dir():
            raise SystemExit(f"{folder}: no KITTI-layout world with ground truth (poses/) there")
        return
    from slam.simulation import simulate
    from slam.simulation.params import SimParams

    kind, seed = sim
    logger.info("%s world, seed %d: %s (simulated unless complete there)", kind, seed, folder)
    simulate(folder, seed, params=SimParams(world=kind))


def run_world(world: Path, results: Path, config_path: Path | None, max_scans: int | None) -> None:
    """A SLAM run of `world` into `results`, unless a finished one of the same config and length is there."""
    from slam.config import dump_config, load_config
    from slam.datasets import get_dataset
    from slam.runner import run_sequence

    config = load_config(config_path)
    stamp = {"world": str(world.resolve()), "max_scans": max_scans}
    marker = results / "nees_run.json"
    if ((results / "metrics.json").exists() and marker.exists() and json.loads(marker.read_text()) == stamp
            and (results / "config.yaml").read_text() == dump_config(config)):
        logger.info("%s: reusing the finished run", results)
        return
    dataset = get_dataset("kitti", world, sequence="00")
    summary = run_sequence(dataset, config, results, progress=False, max_scans=max_scans)
    marker.write_text(json.dumps(stamp))
    ate = summary.metrics.get("trajectory", {})
    logger.info("%s: %d loops accepted, %d rejected, %s wrong; ATE %.3f -> %.3f m", results,
                summary.loops_accepted, summary.loops_rejected, summary.metrics["loops"].get("wrong"),
                ate.get("before", {}).get("ate_rmse_m", float("nan")), ate.get("after", {}).get("ate_rmse_m", float("nan")))


def ground_truth(world: Path) -> np.ndarray:
    from slam.datasets import get_dataset

    return get_dataset("kitti", world, sequence="00").gt_poses


def print_table(rows: list[dict]) -> None:
    head = (f"{'world':16s} {'set':5s} {'loops':>5s} {'mean':>7s} {'median':>7s} {'<=95%':>6s} {'rot':>6s} "
            f"{'trans':>6s} {'rms_t_m':>8s} {'sig_t_m':>8s} {'rms_r_deg':>9s} {'wrong':>5s} {'gate':>7s}")
    print(head)
    for r in rows:
        if not r.get("loops"):
            print(f"{r['world']:16s} {r.get('set', ''):5s} {0:5d}")
            continue
        gate = f"{r['gate_mean']:7.2f}" if "gate_mean" in r else f"{'':>7s}"
        print(f"{r['world']:16s} {r.get('set', ''):5s} {r['loops']:5d} {r['mean']:7.2f} {r['median']:7.2f} "
              f"{r['within_95']:6.2f} {r['mean_rot']:6.2f} {r['mean_trans']:6.2f} {r['rms_trans_axis_m']:8.4f} "
              f"{r['median_sigma_trans_m']:8.4f} {r['rms_rot_axis_deg']:9.4f} {r['wrong']:5d} {gate}")
    print(f"chi2(6): mean 6, median {chi2.median(6):.2f}, share within {BOUND_95:.2f}: 0.95; rot / trans "
          f"blocks: mean 3 each")


def odometry_report(jobs: list[tuple[str, Path, Path]], fit: set[str]) -> dict:
    """The odometry-edge table (slam.bench.odometry_nees) of (name, results, world) jobs, printed,
    and the inflation fitted on the `fit` worlds' edges."""
    from slam.bench.odometry_nees import edge_errors, fit_odometry_inflation, print_edge_table, summarize_edges
    from slam.datasets import get_dataset

    rows, chosen = [], {"fit": [], "check": []}
    k_runs = set()
    for name, results, world in jobs:
        dataset = get_dataset("kitti", world, sequence="00")
        pg = run_config(results).get("pose_graph", {})
        edges = edge_errors(results, dataset.gt_poses, dataset.from_gt_frame, pg)
        label = "fit" if name in fit else "check"
        chosen[label] += edges
        k_runs.add(pg.get("odometry_covariance_inflation"))
        rows.append({"world": name, "set": label, **summarize_edges(edges)})
    rows += [{"world": f"all {label}", "set": label, **summarize_edges(e)} for label, e in chosen.items() if e]
    print()
    print_edge_table(rows)
    out = {"rows": rows}
    if chosen["fit"] and len(k_runs) == 1 and None not in k_runs:
        k = fit_odometry_inflation(chosen["fit"], k_runs.pop())
        if k is not None:
            print(f"fit on {', '.join(sorted(fit))}: pose_graph.odometry_covariance_inflation {k:.4g}")
            out["odometry_covariance_inflation"] = k
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", default=DEFAULT_WORLDS, help="comma-separated kind:seed or world folders")
    ap.add_argument("--fit", default=DEFAULT_FIT, help="the worlds to fit covariance_inflation on ('' : no fit)")
    ap.add_argument("--worlds-dir", type=Path, default=Path("/tmp/nees_worlds"))
    ap.add_argument("--runs-dir", type=Path, default=Path("/tmp/nees_runs"))
    ap.add_argument("--score", action="append", default=[], metavar="RESULTS=WORLD",
                    help="score a finished results folder against a world's ground truth (no run)")
    ap.add_argument("--config", "-c", type=Path)
    ap.add_argument("--max-scans", type=int)
    ap.add_argument("--quick", action="store_true", help=f"the first two worlds, {QUICK_SCANS} scans")
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for noisy in ("slam", "loopclosure", "verification"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    logger.setLevel(logging.INFO)
    specs = [s for s in args.worlds.split(",") if s]
    max_scans = args.max_scans
    if args.quick:
        specs, max_scans = specs[:2], max_scans or QUICK_SCANS
    fit = {world_path(s, args.worlds_dir)[0] for s in args.fit.split(",") if s}
    jobs = []  # (name, results folder, world folder)
    if args.score:
        for item in args.score:
            results, world = item.split("=", 1)
            jobs.append((Path(results).name, Path(results), Path(world)))
    else:
        for spec in specs:
            name, folder, sim = world_path(spec, args.worlds_dir)
            ensure_world(folder, sim)
            results = args.runs_dir / (name + (f"_{max_scans}" if max_scans else ""))
            run_world(folder, results, args.config, max_scans)
            jobs.append((name, results, folder))
    rows, per_job = [], {}
    for name, results, world in jobs:
        loops = loop_errors(results, ground_truth(world))
        per_job[name] = (results, loops)
        rows.append({"world": name, "set": "fit" if name in fit else "check", "results": str(results),
                     **summarize(loops)})
    for label in ("fit", "check"):
        chosen = [lp for name, (_, loops) in per_job.items() if (name in fit) == (label == "fit") for lp in loops]
        if chosen and any(r["set"] == label for r in rows):
            rows.append({"world": f"all {label}", "set": label, **summarize(chosen)})
    print_table(rows)
    report = {"rows": rows}
    fitting = [(per_job[n][0], per_job[n][1]) for n in per_job if n in fit]
    if (any(loops for _, loops in fitting)
            and all("covariance_inflation" in run_config(r).get("verification", {}) for r, _ in fitting)):
        from slam.config import load_config

        ver = load_config(args.config).verification  # the floor the fitted k is for: this config's
        floor = np.diag([np.radians(ver.covariance_floor_deg) ** 2] * 3 + [ver.covariance_floor_m ** 2] * 3)
        errors, unit = [], []
        for results, loops in fitting:
            errors += [lp.error for lp in loops]
            unit += registration_covariances(results, loops)
        k = fit_inflation(errors, unit, floor)
        k_bare = float(np.mean([e @ np.linalg.solve(C, e) for e, C in zip(errors, unit)]) / 6)
        k_model, b = fit_inflation_model(errors, unit, floor, ver.covariance_reference_m)
        print(f"fit on {', '.join(sorted(fit))} ({len(errors)} loops): one inflation: covariance_inflation {k:.4g} "
              f"with the floor {ver.covariance_floor_m:g} m / {ver.covariance_floor_deg:g} deg ({k_bare:.4g} without "
              f"a floor); growing with the registration's sigma s: covariance_inflation {k_model:.4g}, "
              f"covariance_inflation_exponent {b:.3g} (s / {ver.covariance_reference_m:g} m)")
        report["fit"] = {"worlds": sorted(fit), "loops": len(errors), "covariance_inflation_single": k,
                         "without_floor": k_bare, "covariance_inflation": k_model,
                         "covariance_inflation_exponent": b, "covariance_reference_m": ver.covariance_reference_m,
                         "floor_m": ver.covariance_floor_m, "floor_deg": ver.covariance_floor_deg}
    report["odometry"] = odometry_report(jobs, fit)
    if args.output:
        args.output.write_text(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
