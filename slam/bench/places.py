"""`pse-slam bench places`: the paper's place-recognition benchmark on synthetic worlds never trained on.

Protocol (see docs/design.md, "Evaluation protocols"): in each world (seeds >= 1000; training uses < 1000)
places are arc lengths at least `spacing_m` apart. The reference pass has one local map per place
(turn 0, parked cars `pass_cars(0)`). Every (shift d, turn a) cell is a query pass with its own cars
and noise: one local map per place at arc length s + d or s - d (sign drawn per place, flipped if
it would leave the route), sensor turned by a about its vertical axis. A query's true match is its
own reference place; references are ranked by the method's own `distance()` within the same world.

With `local_maps` set (`--local-maps dom,accumulate,scan`), every map comes from a drive pass instead
(slam/simulation/drive.py): scans every metre from 10 m + half a window before the place to half a
window after it, with moving cars on the road, registered by the odometry; each local-map kind is fed
the same scans, odometry poses and uncertainties, and builds the place's map at the centre scan as
the SLAM run does. Rows are then named `method@kind`.

Every local map is generated once and described by all methods. Rows are saved per
(method, world, pass) under `rows/` with a fingerprint of everything that shaped them, so a rerun
into the same folder resumes and refuses rows made with other settings.
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slam.errors import ConfigError, SlamError

if TYPE_CHECKING:
    from slam.simulation.params import SimParams

logger = logging.getLogger(__name__)
PROTOCOL_VERSION = 1
# The paper's cells, the one definition of the averaging range ('paper_cells', the CLI's table):
# shifts 0 to PAPER_MAX_SHIFT_M (m) x turns 0 to PAPER_MAX_TURN_DEG (deg).
PAPER_MAX_SHIFT_M, PAPER_MAX_TURN_DEG = 8.0, 135.0
DRIVE_WARMUP_M, DRIVE_STEP_M = 10.0, 1.0
LOCAL_MAP_KINDS = ("dom", "accumulate", "scan")


@dataclass(frozen=True)
class Method:
    """A benchmarked method: registry name, its parameters, and whether it may read dataset labels."""

    descriptor: str
    params: dict = field(default_factory=dict)
    uses_labels: bool = False


# The one table of benchmarked methods. Only the "-labels" rows see the simulator's labels; the
# others get bare points so a segmenter cannot lean on ground truth.
METHODS: dict[str, Method] = {
    "pse-match-labels": Method("pse-match", {"segmenter": "labels"}, uses_labels=True),
    "pse-match-geometric": Method("pse-match", {"segmenter": "geometric"}),
    "pse-match-learned": Method("pse-match", {"segmenter": "learned"}),
    "pse-match-sc-labels": Method("pse-match-sc", {"pse_match": {"segmenter": "labels"}}, uses_labels=True),
    "pse-match-sc-geometric": Method("pse-match-sc", {"pse_match": {"segmenter": "geometric"}}),
    "scan-context": Method("scan-context"),
    "m2dp": Method("m2dp"),
    "fast-histogram": Method("fast-histogram"),
}
QUICK_METHODS = ("scan-context", "fast-histogram")


def method_entry(name: str) -> Method:
    """The METHODS entry of a row name ("method" or "method@local-map-kind")."""
    return METHODS[name.split("@")[0]]


@dataclass(frozen=True)
class BenchSetup:
    """Worlds and cells of one benchmark. sim: world parameters (None: the defaults)."""

    seeds: tuple[int, ...] = (1000, 1001)
    spacing_m: float = 25.0
    shifts_m: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)
    turns_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0)
    max_places: int | None = None
    sim: SimParams | None = None
    azimuth_steps: int = 1024
    local_maps: tuple[str, ...] = ()  # empty: the 5-scan maps of PlaceWorld.local_map
    drive_cars: int = 6  # moving cars per drive pass
    local_map_config: dict = field(default_factory=dict)  # LocalMapConfig overrides for every kind

    def local_map_settings(self, kind: str):
        from slam.config import LocalMapConfig

        return LocalMapConfig(**{**self.local_map_config, "kind": kind})

    def world_key(self, seed: int) -> dict:
        """Everything that decides the places and local maps of one world."""
        sim = None if self.sim is None else self.sim.model_dump()
        key = {"protocol": PROTOCOL_VERSION, "seed": seed, "spacing_m": self.spacing_m,
               "max_places": self.max_places, "sim": sim, "azimuth_steps": self.azimuth_steps}
        if self.local_maps:
            key["drive"] = {"cars": self.drive_cars, "warmup_m": DRIVE_WARMUP_M, "step_m": DRIVE_STEP_M,
                            "local_map": self.local_map_settings("dom").model_dump()}
        return key


def make_setup(quick: bool = False, *, seeds=None, spacing_m=None, shifts_m=None, turns_deg=None,
               max_places=None, local_maps=None, **extra) -> BenchSetup:
    """The default (or `quick`: 1 world, 6 places, shifts 0,4 m, turns 0,180 deg) setup; given values win."""
    base = BenchSetup()
    if quick:
        base = BenchSetup(seeds=base.seeds[:1], shifts_m=(0.0, 4.0), turns_deg=(0.0, 180.0), max_places=6)
    chosen = {"seeds": seeds, "spacing_m": spacing_m, "shifts_m": shifts_m, "turns_deg": turns_deg,
              "max_places": max_places, "local_maps": local_maps}
    over = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in chosen.items() if v is not None}
    setup = BenchSetup(**{**asdict(base), **over, **extra})
    if not setup.seeds or not setup.shifts_m or not setup.turns_deg:
        raise ConfigError("bench places: seeds, shifts and turns must not be empty")
    bad = [k for k in setup.local_maps if k not in LOCAL_MAP_KINDS]
    if bad:
        raise ConfigError(f"bench places: unknown local map kind(s) {', '.join(bad)}; known: {', '.join(LOCAL_MAP_KINDS)}")
    if any(s < 1000 for s in setup.seeds):
        logger.warning("seeds < 1000 are training worlds; recall there is not held-out")
    return setup


def resolve_methods(quick: bool = False, names: list[str] | None = None) -> list[str]:
    """Method names to run (default: all of METHODS, quick: QUICK_METHODS); unknown names raise."""
    names = list(names or (QUICK_METHODS if quick else METHODS))
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    return names


@dataclass(frozen=True)
class Pass:
    """One pass over all places: the reference (shift 0, turn 0, cars 0) or a query cell."""

    name: str
    shift_m: float
    turn_deg: float

    @property
    def car_seed(self) -> int:
        # Derived from the name, so a cell gets the same cars and noise whatever other cells run.
        return 0 if self.name == "ref" else 1 + int(hashlib.sha256(self.name.encode()).hexdigest()[:7], 16)


REFERENCE = Pass("ref", 0.0, 0.0)


def query_passes(setup: BenchSetup) -> list[Pass]:
    return [Pass(f"d{d:g}_t{a:g}", float(d), float(a)) for d in setup.shifts_m for a in setup.turns_deg]


def true_match_ranks(dist: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(Q,) 0-based rank of each query's true reference in its row of dist (Q, R), smaller is closer.

    Ties count against the query (a constant descriptor ranks every true match last); NaN is worst.
    """
    d = np.where(np.isnan(dist), np.inf, np.asarray(dist, dtype=float))
    true = d[np.arange(len(truth)), truth]
    return (d <= true[:, None]).sum(axis=1) - 1


def top_k(database_size: int) -> dict[str, int]:
    """The k of recall@1, @10 and @1% (max(1, round(1% of the database)))."""
    return {"recall@1": 1, "recall@10": 10, "recall@1%": max(1, int(round(0.01 * database_size)))}


def recall_hits(dist: np.ndarray, truth: np.ndarray) -> dict[str, int]:
    """Number of queries whose true match is within each top k (see `top_k`) of a (Q, R) matrix."""
    ranks = true_match_ranks(dist, truth)
    return {name: int((ranks < k).sum()) for name, k in top_k(dist.shape[1]).items()}


def _source_digest(files) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:12]


class RowStore:
    """Descriptions of one (method, world, pass) in `root/<method>/w<seed>_<pass>.npz`.

    Each file carries a fingerprint of the world settings, the method's table entry and the pass (a
    mismatch refuses the file), and digests of the simulator's and the descriptor module's source (a
    mismatch only warns: the repository is edited while benchmarks run; model weights are not covered).
    """

    def __init__(self, root: Path, setup: BenchSetup, descriptors: dict):
        import inspect

        import slam.simulation

        self.root, self.setup, self._warned = root, setup, set()
        sim_code = _source_digest(sorted(Path(slam.simulation.__file__).parent.glob("*.py")))
        module = {n: _source_digest([inspect.getsourcefile(type(d))]) for n, d in descriptors.items()}
        if setup.local_maps:  # the local maps' code shapes the rows too
            import slam.local_maps.dom
            import slam.local_maps.builders

            maps = _source_digest([slam.local_maps.dom.__file__, slam.local_maps.builders.__file__])
            module = {n: f"{m}+{maps}" for n, m in module.items()}
        self.code = {n: json.dumps({"simulation": sim_code, "descriptor": module[n]}) for n in descriptors}

    def path(self, method: str, seed: int, pass_: Pass) -> Path:
        return self.root / method / f"w{seed}_{pass_.name}.npz"

    def fingerprint(self, method: str, seed: int, pass_: Pass) -> str:
        key = {**self.setup.world_key(seed), "method": asdict(method_entry(method)), "pass": asdict(pass_)}
        if "@" in method:
            key["local_map"] = method.split("@")[1]
        return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def done(self, method: str, seed: int, pass_: Pass) -> bool:
        """True when compatible rows exist; rows with another fingerprint raise instead of being reused."""
        path, now = self.path(method, seed, pass_), self.fingerprint(method, seed, pass_)
        if not path.is_file():
            return False
        with np.load(path, allow_pickle=False) as f:
            old, code = str(f["fingerprint"]), str(f["code"]) if "code" in f else "unknown"
        if old != now:
            raise ConfigError(f"{path}: rows were made with other settings (fingerprint {old}, now {now});"
                              " use a new --output, or --no-resume to recompute")
        if code != self.code[method] and method not in self._warned:
            self._warned.add(method)
            logger.warning("reusing %s rows written by other source code (%s, now %s); "
                           "use --no-resume if the change affects describe()", method, code, self.code[method])
        return True

    def save(self, method: str, seed: int, pass_: Pass, rows: list, ms, cpu_ms, s) -> None:
        path = self.path(method, seed, pass_)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, fingerprint=np.array(self.fingerprint(method, seed, pass_)), code=np.array(self.code[method]),
                 ms=np.asarray(ms), cpu_ms=np.asarray(cpu_ms), s=np.asarray(s),
                 vector=_pack([r.vector for r in rows]), key=_pack([r.key for r in rows]),
                 extra=_pack([r.extra for r in rows]))
        tmp.replace(path)  # atomic: an interrupted write never leaves a half file that looks done

    def load(self, method: str, seed: int, pass_: Pass) -> tuple[list, np.ndarray, np.ndarray]:
        """(descriptions in place order, describe wall ms and process CPU ms per place)."""
        from loopclosure.types import Description

        with np.load(self.path(method, seed, pass_), allow_pickle=True) as f:  # our own files only
            vec, key, extra, ms, cpu = f["vector"], f["key"], f["extra"], f["ms"], f["cpu_ms"]
        return [Description(vec[i], key[i], extra[i]) for i in range(len(vec))], ms, cpu


def _pack(values: list) -> np.ndarray:
    """Stack equal-shape arrays; anything else (None, dicts, ragged) goes into an object array."""
    if all(isinstance(v, np.ndarray) and v.dtype != object for v in values) and len({v.shape for v in values}) == 1:
        return np.stack(values)
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def build_methods(names: list[str]) -> tuple[dict, dict[str, str]]:
    """({name: descriptor}, {name: why it was skipped}); a method that fails to build is skipped with a warning."""
    from loopclosure.descriptors import get_descriptor

    built, skipped = {}, {}
    for name in names:
        m = METHODS[name]
        try:
            built[name] = get_descriptor(m.descriptor, **m.params)
        except Exception as e:  # noqa: BLE001  (a method under construction must not stop the others)
            skipped[name] = f"{type(e).__name__}: {e}"
            logger.warning("skipping method %s (could not build %s): %s", name, m.descriptor,
                           skipped[name])
    return built, skipped


@dataclass
class BenchResult:
    """folder: the output folder; summary: as summary.json; skipped: {method: why}."""

    folder: Path
    summary: dict
    skipped: dict[str, str]


def run_bench(setup: BenchSetup, methods: list[str], output: Path, *, resume: bool = True,
              progress: bool = True) -> BenchResult:
    """Describe every reference and query map with every method, rank, and write the report files.

    Rows already in `output/rows` with the same fingerprint are reused (resume: False deletes them first).
    """
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    if not resume and (output / "rows").exists():
        shutil.rmtree(output / "rows")
    built, skipped = build_methods(methods)
    if not built:
        raise SlamError(f"bench places: no method could be built ({_reasons(skipped)})")
    if setup.local_maps:  # one row set per (method, local map kind), sharing the descriptor object
        built = {f"{n}@{k}": d for n, d in built.items() for k in setup.local_maps}
    store = RowStore(output / "rows", setup, built)
    todo = _pending(setup, built, store)  # before any work or write: an incompatible folder fails here
    config = {"worlds": [setup.world_key(s) for s in setup.seeds], "shifts_m": setup.shifts_m,
              "turns_deg": setup.turns_deg, "methods": {n: asdict(method_entry(n)) for n in built}}
    (output / "config.json").write_text(json.dumps(config, indent=2, default=str))  # for people; rows self-check
    failed = _describe_all(setup, built, store, todo, progress)
    skipped.update(failed)
    built = {n: d for n, d in built.items() if n not in failed}
    if not built:
        raise SlamError(f"bench places: every method failed ({_reasons(failed)})")
    cells, methods_summary = evaluate(setup, built, store, progress)
    protocol = protocol_text(setup)
    for m in methods_summary.values():
        m.update(seeds=list(setup.seeds), protocol=protocol)
    summary = {"protocol": protocol, "seeds": list(setup.seeds), "methods": methods_summary, "skipped": skipped}
    write_report(output, cells, summary, setup)
    return BenchResult(output, summary, skipped)


def _reasons(why: dict[str, str]) -> str:
    return "; ".join(f"{name}: {reason}" for name, reason in why.items())


def _pending(setup: BenchSetup, built: dict, store: RowStore) -> dict[int, list[tuple[Pass, list[str]]]]:
    """{seed: [(pass, methods still lacking its rows)]}; raises on rows made with other settings."""
    todo: dict[int, list] = {}
    for seed in setup.seeds:
        for p in [REFERENCE, *query_passes(setup)]:
            names = [n for n in built if not store.done(n, seed, p)]
            if names:
                todo.setdefault(seed, []).append((p, names))
    return todo


def _describe_all(setup: BenchSetup, built: dict, store: RowStore, todo: dict, progress: bool) -> dict[str, str]:
    """Generate each pending (world, pass) once and describe it by its methods; {method: error} of failures."""
    from tqdm import tqdm

    from slam.simulation.places import PlaceWorld

    worlds = {}
    for seed in todo:
        world = PlaceWorld(seed, setup.sim, azimuth_steps=setup.azimuth_steps)
        places = world.choose_places(setup.spacing_m, max_places=setup.max_places)
        if len(places) < 2:
            raise ConfigError(f"bench places: world {seed} has {len(places)} place(s) at {setup.spacing_m} m spacing")
        worlds[seed] = (world, places)
    failed: dict[str, str] = {}
    total = sum(len(worlds[seed][1]) * len(jobs) for seed, jobs in todo.items())
    with tqdm(total=total, desc="bench places", unit="map", dynamic_ncols=True, disable=not progress) as bar:
        for seed, jobs in todo.items():
            for p, names in jobs:
                _describe_pass(seed, *worlds[seed], p, {n: built[n] for n in names}, store, bar, failed, setup)
    return failed


def _describe_pass(seed: int, world, places: np.ndarray, pass_: Pass, descriptors: dict, store: RowStore, bar,
                   failed: dict[str, str], setup: BenchSetup) -> None:
    """One map per place of this pass (per local-map kind with the drive protocol), described by
    each method (timed), then saved per method."""
    from loopclosure.types import LocalMap

    scene = world.scene(world.pass_cars(pass_.car_seed))
    rows = {n: ([], [], []) for n in descriptors}
    used_s = []
    drive = bool(setup.local_maps)
    for i, s in enumerate(places):
        rng = np.random.default_rng([seed, 9, pass_.car_seed, i])  # fresh noise per (world, pass, place)
        if drive:
            half = setup.local_map_settings("dom").window_m / 2
            q = _query_arc(world, float(s), pass_.shift_m, rng, (DRIVE_WARMUP_M + half, half))
            maps = drive_local_maps(world, scene, q, rng, pass_.turn_deg, setup)
            used_s.append(q)
        else:
            pm = world.local_map(scene, _query_arc(world, float(s), pass_.shift_m, rng), rng, pass_.turn_deg)
            maps = {None: pm.local_map}
            used_s.append(pm.s)
        for name, desc in descriptors.items():
            if name in failed:
                continue
            full = maps[name.split("@")[1] if drive else None]
            lm = full if method_entry(name).uses_labels else LocalMap(full.points, None, view=full.view)
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                d = desc.describe(lm)
            except Exception as e:  # noqa: BLE001  (one broken method must not stop the benchmark)
                failed[name] = f"{type(e).__name__}: {e}"
                logger.warning("method %s failed to describe and is dropped: %s", name, failed[name])
                continue
            rows[name][1].append(1e3 * (time.perf_counter() - t0))
            rows[name][2].append(1e3 * (time.process_time() - c0))
            rows[name][0].append(d)
        bar.update(1)
    for name, (descs, ms, cpu) in rows.items():
        if name not in failed:
            store.save(name, seed, pass_, descs, ms, cpu, used_s)


def drive_local_maps(world, scene, s: float, rng: np.random.Generator, turn_deg: float, setup: BenchSetup) -> dict:
    """{kind: LocalMap} of the place at arc s: a drive pass (with traffic) registered by the odometry,
    every kind fed the same scans, odometry poses and uncertainties, built at the centre scan."""
    from slam.config import load_config
    from slam.local_maps.builders import get_local_map
    from slam.odometry.kinds import make_odometry
    from slam.simulation.drive import centre_index, drive_pass

    window = setup.local_map_settings("dom").window_m
    scans = drive_pass(world, scene, s, rng, turn_deg, window_m=window, warmup_m=DRIVE_WARMUP_M,
                       step_m=DRIVE_STEP_M, cars=setup.drive_cars)
    cfg = load_config()
    odometry = make_odometry(cfg.data, cfg.odometry)
    builders = {k: get_local_map(setup.local_map_settings(k)) for k in setup.local_maps}
    centre, at, maps = centre_index(window, DRIVE_WARMUP_M, DRIVE_STEP_M), {}, {}
    for k, scan in enumerate(scans):
        odom = odometry.register(scan.points, None)
        for name, b in builders.items():
            b.add_scan(odom.T_world_scan, odom.points, scan.labels, odom.sigma)
            if k == centre:
                at[name] = (odom.T_world_scan.copy(), b.travelled)
            if name in at and name not in maps and b.ready(at[name][1]):  # as the SLAM pipeline does
                maps[name] = b.build(*at[name])
    return {name: maps[name] if name in maps else b.build(*at[name]) for name, b in builders.items()}


def _query_arc(world, s: float, shift_m: float, rng: np.random.Generator,
               extent: tuple[float, float] | None = None) -> float:
    """s + or - shift_m, the sign drawn; flipped when the local map's scans (extent: metres before
    and after the place, default the PlaceWorld scan offsets) would leave the route."""
    sign = 1.0 if rng.random() < 0.5 else -1.0
    before, after = extent or (-float(np.min(world.offsets)), float(np.max(world.offsets)))
    lo, hi = before, world.length - after
    options = [s + sign * shift_m, s - sign * shift_m]
    for ok_lo, ok_hi in ((lo, hi), (0.0, world.length)):
        for q in options:
            if ok_lo <= q <= ok_hi:
                return q
    raise ConfigError(f"bench places: a {shift_m} m shift of the place at {s:.1f} m leaves the route")


def evaluate(setup: BenchSetup, built: dict, store: RowStore, progress: bool = False) -> tuple[list[dict], dict]:
    """(one recall row per method and cell, {method: summary}); queries of all worlds pooled per cell."""
    from tqdm import tqdm

    cells, summary = [], {}
    jobs = [(n, seed) for n in built for seed in setup.seeds]
    counts: dict[tuple[str, str], dict[str, int]] = {}
    wall: dict[str, list] = {n: [] for n in built}
    cpu: dict[str, list] = {n: [] for n in built}
    places = dict.fromkeys(built, 0)
    for name, seed in tqdm(jobs, desc="rank", unit="world", dynamic_ncols=True, disable=not progress):
        refs, ms, cpu_ms = store.load(name, seed, REFERENCE)
        places[name] += len(refs)
        wall[name].append(ms)
        cpu[name].append(cpu_ms)
        for p in query_passes(setup):
            queries, ms, cpu_ms = store.load(name, seed, p)
            wall[name].append(ms)
            cpu[name].append(cpu_ms)
            dist = np.array([[built[name].distance(q, r)[0] for r in refs] for q in queries], dtype=float)
            c = counts.setdefault((name, p.name), dict.fromkeys([*top_k(1), "queries"], 0))
            for k, v in recall_hits(dist, np.arange(len(queries))).items():
                c[k] += v
            c["queries"] += len(queries)
    for name in built:
        rows = []
        for p in query_passes(setup):
            c = counts[(name, p.name)]
            rows.append({"method": name, "shift_m": p.shift_m, "turn_deg": p.turn_deg,
                         **{k: c[k] / c["queries"] for k in top_k(1)}, "queries": c["queries"]})
        cells += rows
        ms, cpu_ms = np.concatenate(wall[name]), np.concatenate(cpu[name])
        summary[name] = {**asdict(method_entry(name)), "paper_cells": _average(rows, paper=True),
                         "all_cells": _average(rows, paper=False),
                         "ms_mean": float(ms.mean()), "ms_p95": float(np.percentile(ms, 95)),
                         "cpu_ms_mean": float(cpu_ms.mean()), "cpu_ms_p95": float(np.percentile(cpu_ms, 95)),
                         "describe_calls": int(len(ms)),
                         "places": places[name], "queries": int(sum(r["queries"] for r in rows))}
    return cells, summary


def _average(rows: list[dict], paper: bool) -> dict | None:
    """Mean recall over the cells (paper: shifts <= PAPER_MAX_SHIFT_M and turns <= PAPER_MAX_TURN_DEG
    only); None if no cell."""
    keep = [r for r in rows if not paper or (r["shift_m"] <= PAPER_MAX_SHIFT_M and r["turn_deg"] <= PAPER_MAX_TURN_DEG)]
    if not keep:
        return None
    return {**{k: float(np.mean([r[k] for r in keep])) for k in top_k(1)}, "cells": len(keep)}


def protocol_text(setup: BenchSetup) -> str:
    most = f"at most {setup.max_places}" if setup.max_places else "all"
    maps = ("local maps: 5 scans at -8..8 m around the place" if not setup.local_maps else
            f"local maps {list(setup.local_maps)} from a drive pass (scans every {DRIVE_STEP_M:g} m from "
            f"{DRIVE_WARMUP_M:g} m + half a window before the place to half a window after, {setup.drive_cars} "
            f"moving cars, odometry poses), built at the centre scan")
    return (f"{maps}; place recognition on synthetic worlds {list(setup.seeds)} (never trained on), places >= "
            f"{setup.spacing_m:g} m apart ({most} per world); reference pass: turn 0, "
            f"cars of pass 0; query cells: shift {list(setup.shifts_m)} m along the route (sign drawn per place) "
            f"x turn {list(setup.turns_deg)} deg, own cars and noise per cell; database: the references of the "
            f"same world, ranked by the method's distance(); recall@1, @10, @1% (max(1, round(1% of the "
            f"database))), ties counted against; 'paper_cells' averages shifts <= {PAPER_MAX_SHIFT_M:g} m x turns "
            f"<= {PAPER_MAX_TURN_DEG:g} deg; ms: wall time of describe() on CPU per local map, segmentation "
            f"included (cpu_ms: process CPU time, all threads)")


def write_report(output: Path, cells: list[dict], summary: dict, setup: BenchSetup) -> None:
    """recall.csv, summary.json and one recall@1 heat map PNG per method into `output`."""
    import csv

    with open(output / "recall.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["method", "shift_m", "turn_deg", *top_k(1), "queries"])
        writer.writeheader()
        writer.writerows({**r, **{k: f"{r[k]:.4f}" for k in top_k(1)}} for r in cells)
    (output / "summary.json").write_text(json.dumps(summary, indent=2))
    for name in summary["methods"]:
        _heatmap(output / f"heatmap_{name}.png", name, [r for r in cells if r["method"] == name], setup)


def _heatmap(path: Path, name: str, rows: list[dict], setup: BenchSetup) -> None:
    from slam.report.plots import plot_recall_heatmap

    grid = np.array([[next(r["recall@1"] for r in rows if r["shift_m"] == d and r["turn_deg"] == a)
                      for a in setup.turns_deg] for d in setup.shifts_m])
    plot_recall_heatmap(path, grid, setup.shifts_m, setup.turns_deg,
                        f"{name}: recall@1, worlds {', '.join(map(str, setup.seeds))}")
