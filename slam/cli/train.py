"""`pse-slam train`: the PSE-Match network on synthetic worlds and/or KITTI-layout sequences."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import app, csv_list, int_ranges, user_errors


@app.command()
@user_errors
def train(out: Path = typer.Option(Path("runs/pse_match"), "--out", "-o", help="checkpoints, best.pt, history; "
                                   "an existing folder resumes"),
          weights_out: Optional[Path] = typer.Option(None, "--weights-out", help="copy the best weights here "
                                                     "(loopclosure/weights/pse_match.pt ships with the package)"),
          config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML of TrainConfig fields"),
          worlds: str = typer.Option("100-107", help="training world seeds (never >= 1000: the benchmark's); a "
                                     "FAMILY: prefix picks another world family, e.g. 100-103,suburb:100-103"),
          single_scans: str = typer.Option("", "--single-scans", help="worlds (same syntax) whose single scans "
                                           "are used as well, as `describe` gets them"),
          val_world: Optional[str] = typer.Option("900", "--val-world", help="validation world seed (recall each "
                                                  "epoch), FAMILY:SEED for another family"),
          val_sequence: Optional[Path] = typer.Option(None, "--val-sequence", help="validate on this KITTI-layout "
                                                      "sequence's keyframe maps instead (its revisits against its "
                                                      "first visits, the first --segmenters)"),
          sequence: list[Path] = typer.Option([], "--sequence", help="KITTI-layout sequence folder with ground "
                                              "truth (and labels/), used as well as / instead of worlds"),
          segmenters: str = typer.Option("labels", help="attribute sources of the training grids, comma-separated"),
          cache: Path = typer.Option(Path("runs/place_cache"), help="where ray-cast place worlds are kept"),
          refine: bool = typer.Option(False, "--refine", help="fine-tune --init (default: the shipped weights) "
                                      "on two worlds/sequences only, at a quarter of the learning rate"),
          init: Optional[Path] = typer.Option(None, "--init", help="start from these weights"),
          tiny: bool = typer.Option(False, "--tiny", help="tiny worlds and network, a few steps (seconds; for tests)"),
          resume: bool = typer.Option(True, help="continue from OUT/checkpoint.pt when present"),
          progress: bool = typer.Option(True, help="show progress bars")) -> None:
    """Train the PSE-Match network on synthetic worlds (and/or sequences); prints validation recall per epoch."""
    import yaml
    from tqdm import tqdm

    from loopclosure.training.train import Trainer, TrainConfig
    from slam.errors import ConfigError
    from slam.training.places import TINY_RECIPE, WorldRecipe, place_set, sequence_place_set, world_cache

    try:
        fields = yaml.safe_load(config.read_text()) or {} if config else {}
        cfg = TrainConfig(**fields)
    except (OSError, yaml.YAMLError, ValueError) as e:
        raise ConfigError(f"{config}: {e}") from None
    chosen = family_worlds(worlds) + [(kind, seed, True) for kind, seed, _ in family_worlds(single_scans)]
    val = family_worlds(val_world)[0] if val_world else None
    if any(seed >= 1000 for _, seed, _ in chosen + ([val] if val else [])):
        raise ConfigError("seeds >= 1000 belong to the place-recognition benchmark; train on others")
    base = WorldRecipe()
    if tiny:
        base = TINY_RECIPE
        cfg = cfg.model_copy(update={"epochs": 2, "steps_per_epoch": 3, "batch": 4, "negatives": 1, "network": {
            "grid": 24, "channels": (4, 4), "resolutions": (24, 12), "bandwidths": (12, 6), "clusters": 4,
            "dim": 32, **cfg.network}})
        chosen = chosen[:2]
    if refine:
        init = init or Path("default")
        cfg = cfg.model_copy(update={"lr": cfg.lr / 4})
    if init is not None:
        from loopclosure.descriptors.pse_match import weights_path
        from loopclosure.model import load_model

        init = weights_path(init)
        net = load_model(init)[0].cfg
    else:
        from loopclosure.model import ModelConfig

        net = ModelConfig(**cfg.network)
    bars: dict[str, tqdm] = {}

    def report(what: str, done: int, total: int) -> None:
        if not progress:
            return
        bar = bars.get(what) or bars.setdefault(what, tqdm(total=total, desc=what, leave=False))
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    sets = []
    for name in (s.strip() for s in segmenters.split(",") if s.strip()):
        sets += [place_set(world_cache(cache, seed, world_recipe(base, kind, single), report), name, net.grid,
                           net.max_range, net.zoom, report) for kind, seed, single in chosen]
        sets += [sequence_place_set(p, name, net.grid, net.max_range, net.zoom,
                                    min_travel_gap_m=cfg.min_travel_gap_m, progress=report) for p in sequence]
    if refine:
        sets = sets[:2]
    if not sets:
        raise ConfigError("nothing to train on: give --worlds or --sequence")
    val_set, val_text, val_segmenter = None, "nothing", segmenters.split(",")[0].strip()
    if val_sequence is not None:
        val_set = sequence_place_set(val_sequence, val_segmenter, net.grid, net.max_range, net.zoom,
                                     min_travel_gap_m=cfg.min_travel_gap_m, progress=report)
        val_text = f"the drive {val_sequence}"
    elif val is not None:
        val_text = f"{val[0]} world {val[1]}"
        val_set = place_set(world_cache(cache, val[1], world_recipe(base, val[0], False), report),
                            val_segmenter, net.grid, net.max_range, net.zoom, report)
    typer.echo(f"training on {len(sets)} place sets ({sum(len(s) for s in sets)} maps), "
               f"validating on {val_text}")
    trainer = Trainer(cfg, sets, val_set, out, init_weights=init, progress=progress)
    meta = {"command": "pse-slam train " + " ".join(f"{k}={v}" for k, v in dict(
        worlds=worlds, single_scans=single_scans, val_world=val_world, val_sequence=val_sequence,
        sequence=[str(p) for p in sequence], segmenters=segmenters, refine=refine,
        tiny=tiny).items()), "recipe": base.__dict__}
    history = trainer.run(resume=resume, weights_out=weights_out, meta=meta)
    if history:
        typer.echo(f"best validation: {trainer.best:.3f}; weights: {out / 'best.pt'}"
                   + (f" -> {weights_out}" if weights_out else ""))


def family_worlds(text: str) -> list[tuple[str, int, bool]]:
    """'100-101,suburb:100-102' -> [("town", 100, False), ..., ("suburb", 102, False)]: a FAMILY: prefix
    holds until the next one."""
    from typing import get_args

    from slam.errors import ConfigError
    from slam.simulation.params import WorldKind

    out, kind = [], "town"
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        if ":" in part:
            kind, _, part = part.partition(":")
            if kind not in get_args(WorldKind):
                known = ", ".join(get_args(WorldKind))
                raise ConfigError(f"unknown world family {kind!r} in {text!r} (one of {known})")
        out += [(kind, seed, False) for seed in int_ranges(part)]
    return out


def world_recipe(base, kind: str, single_scan: bool):
    """The recipe of one training world: base, with the family and (single_scan) one scan per map."""
    from dataclasses import replace

    over = dict(base.sim_overrides, **({} if kind == "town" else {"world": kind}))
    return replace(base, sim_overrides=over, **({"scan_offsets_m": (0.0,)} if single_scan else {}))


@app.command("train-segmenter")
@user_errors
def train_segmenter_cmd(out: Path = typer.Option(..., "--out", help="weights file to write"),
                        seeds: str = typer.Option("500-504", help="simulation seeds (never 0, 1 or >= 1000)"),
                        scans: int = typer.Option(120, help="scans simulated per seed"),
                        every: int = typer.Option(2, help="use every n-th scan as a sample centre"),
                        steps: int = typer.Option(3000), batch: int = typer.Option(8),
                        crop: int = typer.Option(256, help="azimuth crop width (pixels) while training"),
                        lr: float = typer.Option(4e-3),
                        channels: str = typer.Option("8,16,32,64", help="widths per resolution level"),
                        seed: int = typer.Option(0, help="seed of the sample choice and of the network"),
                        # one thread: on shared cores, two OpenMP threads wait on each other
                        threads: int = typer.Option(1, help="torch CPU threads"),
                        data: Optional[Path] = typer.Option(None, help="folder for the simulated sequences "
                                                            "(default: temporary)")) -> None:
    """Train the "learned" range-image segmenter on simulated labelled sequences and write its weights."""
    from slam.training.segmenter import train_segmenter

    meta = train_segmenter(out, int_ranges(seeds), scans=scans, every=every, steps=steps, batch=batch, crop=crop,
                           lr=lr, channels=tuple(csv_list(channels, int)), seed=seed, threads=threads, data=data)
    typer.echo(f"wrote {out}: {meta['samples']} samples, {meta['steps']} steps, final loss {meta['final_loss']}")
