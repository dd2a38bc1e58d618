"""The PSE-Match network: spherical convolutions in the harmonic domain, NetVLAD per attribute branch.

Each static attribute (ground, structure, object) has its own branch. A branch is a stack of zonal
spherical convolutions: the signal is taken to spherical-harmonic coefficients with torch-harmonics'
real SHT on the equiangular grid, every degree l mixes channels with its own weights (the
coefficients of a filter that is symmetric about the pole), and the inverse SHT takes it back to the
grid, possibly at a coarser resolution. A convolution of this kind commutes with every rotation of
the sphere; pointwise non-linearities commute with rotations that permute grid cells, such as a yaw
turn by a whole number of columns. NetVLAD then sums over all cells (weighted by cell area), so the
branch descriptor does not change when the sensor turns. The branch descriptors are concatenated,
mixed by one linear layer and L2-normalised into the global descriptor.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class ModelConfig:
    """Architecture; stored in every checkpoint so that weights rebuild their network.

    grid: input grid size n (n x n, equiangular). channels: per spherical convolution layer
    (input first); resolutions: grid size after each layer; bandwidths: harmonic degrees kept by each
    layer (at most half the smaller grid). clusters: NetVLAD clusters per branch. dim: output size.
    """

    branches: int = 3
    in_channels: int = 2
    grid: int = 60
    channels: tuple[int, ...] = (8, 16, 16)
    resolutions: tuple[int, ...] = (60, 30, 30)
    bandwidths: tuple[int, ...] = (30, 15, 15)
    clusters: int = 16
    dim: int = 256
    zoom: float = 2.0  # elevation stretch of the projection (see loopclosure.projection)
    latitude: bool = True  # add cos(colatitude) as an input channel (see PSEMatchNet)
    max_range: float = 50.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class SphericalConv(nn.Module):
    """Zonal spherical convolution, one filter bank per branch: (B, G, Cin, n_in, n_in) -> (B, G, Cout, n_out, n_out).

    out_lm = sum_c w[g, c, o, l] * in_lm[c] for degrees l < lmax: the convolution theorem on the
    sphere for filters symmetric about the pole. All G branches share one SHT call.
    """

    def __init__(self, groups: int, cin: int, cout: int, n_in: int, n_out: int, lmax: int):
        super().__init__()
        from torch_harmonics import InverseRealSHT, RealSHT

        if 2 * lmax > min(n_in, n_out):
            raise ValueError(f"bandwidth {lmax} needs grids of at least {2 * lmax}, got {n_in}->{n_out}")
        self.sht = RealSHT(n_in, n_in, lmax=lmax, mmax=lmax, grid="equiangular")
        self.isht = InverseRealSHT(n_out, n_out, lmax=lmax, mmax=lmax, grid="equiangular")
        self.weight = nn.Parameter(torch.randn(groups, cin, cout, lmax) * math.sqrt(2.0 / cin))
        self.bias = nn.Parameter(torch.zeros(groups, cout, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = torch.view_as_real(self.sht(x))  # (B, G, Cin, L, M, 2)
        c = torch.einsum("bgilmr,giol->bgolmr", c, self.weight)
        return self.isht(torch.view_as_complex(c.contiguous())) + self.bias


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelovic et al. 2016) per branch over weighted grid cells: (B, G, C, n, n) -> (B, G, K*C)."""

    def __init__(self, groups: int, channels: int, clusters: int, cell_weights: torch.Tensor):
        super().__init__()
        self.assign_weight = nn.Parameter(torch.randn(groups, clusters, channels) * 0.1)
        self.assign_bias = nn.Parameter(torch.zeros(groups, clusters, 1))
        self.centroids = nn.Parameter(torch.randn(groups, clusters, channels) * 0.1)
        self.register_buffer("cell_weights", cell_weights.reshape(1, 1, 1, -1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, g, c = x.shape[:3]
        x = F.normalize(x.reshape(b, g, c, -1), dim=2)  # (B, G, C, N) unit features per cell
        logits = torch.einsum("gkc,bgcn->bgkn", self.assign_weight, x) + self.assign_bias
        a = torch.softmax(logits, dim=2) * self.cell_weights  # (B, G, K, N)
        vlad = torch.einsum("bgkn,bgcn->bgkc", a, x) - a.sum(-1, keepdim=True) * self.centroids[None]
        vlad = F.normalize(vlad, dim=3)  # intra-normalisation
        return F.normalize(vlad.reshape(b, g, -1), dim=2)


def cell_area_weights(n: int) -> torch.Tensor:
    """(n, n) weights of the equiangular grid cells, proportional to their area (sum 1)."""
    theta = torch.linspace(0, math.pi, n, dtype=torch.float64)
    w = torch.sin(theta).clamp_min(math.sin(math.pi / (2 * (n - 1))))[:, None].expand(n, n)
    return (w / w.sum()).float()


class PSEMatchNet(nn.Module):
    """(B, branches, in_channels, n, n) grids -> ((B, dim) descriptor, (B, branches, K*C) branch vectors).

    The branches have separate weights but run as one batched computation. Zonal filters are
    isotropic, so with orderless pooling the network would not tell up from down (a reflection of the
    sphere); with `latitude` a constant cos(colatitude) channel is added to the input, which keeps
    the invariance to yaw and lets the features depend on elevation.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        g = cfg.branches
        chans = (cfg.in_channels + int(cfg.latitude), *cfg.channels)
        grids = (cfg.grid, *cfg.resolutions)
        lat = torch.cos(torch.linspace(0, math.pi, cfg.grid))[:, None].expand(cfg.grid, cfg.grid)
        self.register_buffer("latitude", lat.reshape(1, 1, 1, cfg.grid, cfg.grid).clone(), persistent=False)
        self.convs = nn.ModuleList(SphericalConv(g, chans[k], chans[k + 1], grids[k], grids[k + 1], cfg.bandwidths[k])
                                   for k in range(len(cfg.channels)))
        self.vlad = NetVLAD(g, chans[-1], cfg.clusters, cell_area_weights(grids[-1]))
        self.head = nn.Linear(g * cfg.clusters * chans[-1], cfg.dim)

    def forward(self, grids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = grids
        if self.cfg.latitude:
            b, g = grids.shape[:2]
            x = torch.cat([grids, self.latitude.expand(b, g, 1, -1, -1)], dim=2)
        for conv in self.convs:
            x = F.leaky_relu(conv(x), 0.1)
        parts = self.vlad(x)
        return F.normalize(self.head(parts.flatten(1)), dim=1), parts


def save_model(path, model: PSEMatchNet, extra: dict | None = None) -> None:
    """Weights plus architecture (and any `extra` metadata) in one torch file, written atomically."""
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    torch.save({"config": model.cfg.to_dict(), "state_dict": model.state_dict(), "meta": extra or {}}, tmp)
    tmp.replace(path)


def load_model(path) -> tuple[PSEMatchNet, dict]:
    """(model in eval mode, metadata) from a file written by `save_model`."""
    blob = torch.load(path, map_location="cpu", weights_only=False)
    model = PSEMatchNet(ModelConfig.from_dict(blob["config"]))
    model.load_state_dict(blob["state_dict"])
    return model.eval(), blob.get("meta", {})
