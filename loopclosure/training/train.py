"""The PSE-Match training loop: seeded, checkpointed every epoch, resumable, validated every epoch.

One step draws `batch` tuples from one place set: an anchor, a positive (within positive_m) and
`negatives` hard negatives (beyond negative_m, nearest under the network of the last refresh); the
other anchors and positives of the batch that lie beyond negative_m count as negatives too. The loss
is the divergence loss of `loopclosure.training.loss`. It runs on the GPU when there is one, and on
several GPUs (or CPU processes) when launched with `torchrun` (torch.distributed, one process each).
"""
from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from loopclosure.model import ModelConfig, PSEMatchNet, save_model
from loopclosure.training.data import PlaceSet, TupleMiner
from loopclosure.training.loss import branch_divergence, lazy_rot, lazy_triplet, rotate_grids

log = logging.getLogger(__name__)


class LossConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    triplet_weight: float = Field(1.0, ge=0)
    rot_weight: float = Field(1.0, ge=0)
    branch_weight: float = Field(0.1, ge=0)
    margin: float = Field(0.5, gt=0, description="triplet margin on squared distances (0..4)")
    branch_margin: float = Field(1.0, gt=0, description="squared distance the branches keep apart")
    rotations_deg: tuple[float, ...] = tuple(range(30, 360, 30))
    rotations_per_step: int = Field(2, ge=0, description="rotations of each anchor drawn per step (LazyRot)")


class TrainConfig(BaseModel):
    """Everything that decides a training run (stored with the weights)."""

    model_config = ConfigDict(extra="forbid")
    seed: int = 0
    epochs: int = Field(12, ge=1)
    steps_per_epoch: int = Field(150, ge=1)
    batch: int = Field(16, ge=2, description="tuples per step")
    negatives: int = Field(2, ge=1, description="hard negatives per tuple")
    lr: float = Field(2e-3, gt=0)
    final_lr_fraction: float = Field(0.05, gt=0, le=1, description="cosine decay to this fraction of lr")
    weight_decay: float = Field(1e-5, ge=0)
    positive_m: float = Field(6.0, gt=0)
    negative_m: float = Field(20.0, gt=0)
    min_travel_gap_m: float = Field(60.0, ge=0, description="on a drive (sequence place sets), a positive is "
                                    "at least this far along the drive: a revisit, not the next keyframe")
    val_true_m: float = Field(5.0, gt=0, description="a validation query is right within this distance")
    hard_pool: int = Field(10, ge=1)
    threads: int | None = Field(None, ge=1)
    loss: LossConfig = LossConfig()
    network: dict = Field(default_factory=dict, description="ModelConfig fields overriding the defaults")


def _ddp() -> tuple[int, int]:
    """(rank, world size); initialises torch.distributed when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return (torch.distributed.get_rank() if world > 1 else 0), world


def describe_set(model: PSEMatchNet, grids: np.ndarray, device: torch.device, batch: int = 64) -> np.ndarray:
    """(M, dim) float32 descriptors of (M, A, 2, n, n) grids."""
    model.eval()
    out = []
    with torch.no_grad():
        for k in range(0, len(grids), batch):
            x = torch.as_tensor(np.asarray(grids[k:k + batch], dtype=np.float32), device=device)
            out.append(model(x)[0].cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, model.cfg.dim), np.float32)


def place_recall(descriptors: np.ndarray, places: PlaceSet, true_m: float, ks: Sequence[int] = (1, 10)) -> dict:
    """Recall@k of every map of passes > 0 against the maps of pass 0 (the reference)."""
    ref, qry = places.pass_id == 0, places.pass_id > 0
    if not ref.any() or not qry.any():
        return {f"recall@{k}": float("nan") for k in ks}
    d = np.sum((descriptors[qry][:, None] - descriptors[ref][None]) ** 2, axis=-1)
    order = np.argsort(d, axis=1)
    gt = np.linalg.norm(places.xy[qry][:, None] - places.xy[ref][None], axis=-1)
    hit = np.take_along_axis(gt, order, axis=1) < true_m
    return {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}


class Trainer:
    """Trains a PSEMatchNet on place sets; `run` resumes from `out_dir/checkpoint.pt` when present."""

    def __init__(self, cfg: TrainConfig, train_sets: list[PlaceSet], val_set: PlaceSet | None, out_dir: Path,
                 init_weights: Path | None = None, progress: bool = True):
        self.cfg, self.train_sets, self.val_set = cfg, train_sets, val_set
        self.out_dir = Path(out_dir)
        self.rank, self.world = _ddp()
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = torch.device(f"cuda:{self.rank % max(torch.cuda.device_count(), 1)}"
                                   if torch.cuda.is_available() else "cpu")
        torch.manual_seed(cfg.seed)
        grid = train_sets[0].grids.shape[-1]
        net_cfg = ModelConfig(**{"grid": grid, **cfg.network})
        if init_weights is not None:
            from loopclosure.model import load_model

            self.model, _ = load_model(init_weights)
            net_cfg = self.model.cfg
        else:
            self.model = PSEMatchNet(net_cfg)
        self.model.to(self.device)
        self.net = (torch.nn.parallel.DistributedDataParallel(self.model) if self.world > 1 else self.model)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.steps_per_rank = max(1, cfg.steps_per_epoch // self.world)  # an epoch is the same work on N ranks
        total = cfg.epochs * self.steps_per_rank
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: cfg.final_lr_fraction + (
            1 - cfg.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
        self.rng = np.random.default_rng([cfg.seed, self.rank])
        self.miners = [TupleMiner(s, cfg.positive_m, cfg.negative_m, self.rng, cfg.hard_pool, cfg.min_travel_gap_m)
                       for s in train_sets]
        self.epoch, self.history, self.best = 0, [], -1.0
        self.init_weights = init_weights
        self.progress = progress and self.rank == 0

    # -- checkpoints -------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        tmp = self.checkpoint_path.with_suffix(".part")
        torch.save({"model": self.model.state_dict(), "opt": self.opt.state_dict(), "sched": self.sched.state_dict(),
                    "epoch": self.epoch, "history": self.history, "best": self.best,
                    "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "config": self.cfg.model_dump(), "network": self.model.cfg.to_dict()}, tmp)
        tmp.replace(self.checkpoint_path)

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.exists():
            return False
        blob = torch.load(self.checkpoint_path, map_location=self.device, weights_only=False)
        if blob["config"] != self.cfg.model_dump() or blob["network"] != self.model.cfg.to_dict():
            from slam.errors import ConfigError

            raise ConfigError(f"{self.checkpoint_path}: written with another training config; "
                              "use another --out folder or delete the checkpoint")
        self.model.load_state_dict(blob["model"])
        self.opt.load_state_dict(blob["opt"])
        self.sched.load_state_dict(blob["sched"])
        self.epoch, self.history, self.best = blob["epoch"], blob["history"], blob["best"]
        self.rng.bit_generator.state = blob["rng"]
        torch.set_rng_state(blob["torch_rng"])
        return True

    # -- one step ----------------------------------------------------------------------------
    def _grids(self, places: PlaceSet, idx: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(places.grids[idx].astype(np.float32), device=self.device)

    def step(self, miner: TupleMiner) -> dict:
        cfg, lc = self.cfg, self.cfg.loss
        places = miner.places
        a, p, n = miner.sample(cfg.batch, cfg.negatives)
        b = len(a)
        rots = ([self.rng.choice(lc.rotations_deg, size=lc.rotations_per_step, replace=False) for _ in range(b)]
                if lc.rotations_per_step and lc.rot_weight > 0 else [])
        idx = np.concatenate([a, p, n.ravel()])
        x = self._grids(places, idx)
        if rots:
            anchors = x[:b]
            x = torch.cat([x] + [torch.stack([rotate_grids(anchors[i], r[j]) for i, r in enumerate(rots)])
                                 for j in range(lc.rotations_per_step)])
        self.net.train()
        desc, parts = self.net(x)
        da, dp = desc[:b], desc[b:2 * b]
        dn_hard = desc[2 * b:2 * b + n.size].reshape(b, cfg.negatives, -1)
        # in-batch negatives: the other anchors and positives beyond negative_m of each anchor
        batch_idx = np.concatenate([a, p])
        gt = np.linalg.norm(places.xy[a][:, None] - places.xy[batch_idx][None], axis=-1)
        mask_in = torch.as_tensor(gt > cfg.negative_m, device=self.device)
        mask_hard = torch.as_tensor(miner.negative_mask[a[:, None], n], device=self.device)
        negs = torch.cat([dn_hard, desc[:2 * b][None].expand(b, -1, -1)], dim=1)
        mask = torch.cat([mask_hard, mask_in], dim=1).float()
        trip = lazy_triplet(da, dp, negs, lc.margin, mask).mean()
        loss = lc.triplet_weight * trip
        out = {"triplet": trip.item()}
        if rots:
            rotated = desc[2 * b + n.size:].reshape(lc.rotations_per_step, b, -1).transpose(0, 1)
            rot = lazy_rot(torch.cat([da[:, None], rotated], dim=1), dp, negs, lc.margin, mask).mean()
            loss = loss + lc.rot_weight * rot
            out["rot"] = rot.item()
        if lc.branch_weight > 0:
            div = branch_divergence(parts[: 2 * b + n.size], lc.branch_margin).mean()
            loss = loss + lc.branch_weight * div
            out["branch"] = div.item()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        out["loss"] = loss.item()
        return out

    # -- epochs ------------------------------------------------------------------------------
    def refresh_negatives(self) -> None:
        for miner in self.miners:
            miner.refresh(describe_set(self.model, miner.places.grids, self.device))

    def validate(self) -> dict:
        if self.val_set is None:
            return {}
        return place_recall(describe_set(self.model, self.val_set.grids, self.device), self.val_set,
                            self.cfg.val_true_m)

    def _keep(self, record: dict, score: float, meta: dict | None) -> None:
        """Log an epoch's record, keep best.pt if its score is the best yet, write the checkpoint."""
        self.history.append(record)
        print(" ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in record.items()), flush=True)
        if score >= self.best:
            self.best = score
            save_model(self.out_dir / "best.pt", self.model,
                       {**(meta or {}), "train": self.cfg.model_dump(), "epoch": record["epoch"], "validation": record})
        self.save_checkpoint()

    def run(self, resume: bool = True, weights_out: Path | None = None, meta: dict | None = None) -> list[dict]:
        """Train the remaining epochs; return the per-epoch history. Writes checkpoint.pt every epoch,
        best.pt (best validation recall@1, or the last epoch without validation) and `weights_out`."""
        from tqdm import tqdm

        self.out_dir.mkdir(parents=True, exist_ok=True)
        if resume and self.load_checkpoint() and self.rank == 0:
            print(f"resuming {self.checkpoint_path} after epoch {self.epoch}")
        sizes = np.array([len(m.anchors) for m in self.miners], dtype=float)
        if not sizes.any():
            from slam.errors import ConfigError

            raise ConfigError("no training map has a positive: a drive (--sequence) needs revisits at least "
                              f"min_travel_gap_m ({self.cfg.min_travel_gap_m:g} m) of travel apart")
        weights = sizes / sizes.sum()
        steps = self.steps_per_rank
        if self.epoch == 0 and not self.history and self.init_weights is not None and self.val_set is not None \
                and self.rank == 0:
            # the starting weights' validation, as "epoch 0": a fine-tune that never beats it keeps them
            record = {"epoch": 0, **self.validate()}
            self._keep(record, record.get("recall@1", -1.0), meta)
        while self.epoch < self.cfg.epochs:
            t0 = time.time()
            if self.epoch > 0:
                self.refresh_negatives()
            bar = tqdm(range(steps), desc=f"epoch {self.epoch + 1}/{self.cfg.epochs}", disable=not self.progress,
                       leave=False)
            sums: dict[str, float] = {}
            for _ in bar:
                stats = self.step(self.miners[self.rng.choice(len(self.miners), p=weights)])
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                bar.set_postfix(loss=f"{stats['loss']:.3f}")
            self.epoch += 1
            if self.rank != 0:
                continue
            record = {"epoch": self.epoch, **{k: v / steps for k, v in sums.items()}, **self.validate(),
                      "seconds": round(time.time() - t0, 1), "lr": self.sched.get_last_lr()[0]}
            self._keep(record, record.get("recall@1", float(self.epoch)), meta)
        if self.rank == 0 and weights_out is not None:
            import shutil

            Path(weights_out).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self.out_dir / "best.pt", weights_out)
        return self.history
