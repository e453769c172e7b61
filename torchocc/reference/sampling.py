"""Sampling helpers shared by the Monte Carlo references."""

from __future__ import annotations

import math

import torch

from ..ggx import orthonormal_basis  # noqa: F401  (re-exported)

__all__ = ["orthonormal_basis", "cosine_directions", "sobol_uniforms", "progress_bar"]


def cosine_directions(normal: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted directions around ``normal (N,3)`` from uniforms ``(N,S)`` -> ``(N,S,3)`` (Malley)."""
    r = torch.sqrt(u1)
    phi = 2.0 * math.pi * u2
    lx, ly = r * torch.cos(phi), r * torch.sin(phi)
    lz = torch.sqrt((1.0 - u1).clamp_min(0.0))
    t1, t2 = orthonormal_basis(normal)
    return lx[..., None] * t1[:, None] + ly[..., None] * t2[:, None] + lz[..., None] * normal[:, None]


def sobol_uniforms(count: int, spp: int, seed: int, *, dims: int = 2, dtype=torch.float64, device=None):
    """``dims`` tensors ``(count, spp)`` of uniforms in [0,1): per-pixel low-discrepancy sets."""
    # Scrambled Sobol points (low discrepancy per pixel), decorrelated across pixels by a
    # random Cranley-Patterson rotation per pixel.
    engine = torch.quasirandom.SobolEngine(dimension=dims, scramble=True, seed=seed)
    pts = engine.draw(spp, dtype=torch.float64)  # (spp, 3)
    gen = torch.Generator().manual_seed(seed + 1)
    shift = torch.rand(count, 1, dims, generator=gen, dtype=torch.float64)
    u = torch.frac(pts[None] + shift)
    return u.to(device=device, dtype=dtype).unbind(-1)


def progress_bar(total: int, enabled, desc: str):
    """A tqdm bar over ``total`` pixels, or None: off when ``enabled`` is False, on when True, and by
    default when stderr is a terminal (and tqdm is installed)."""
    if enabled is False:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    import sys

    if enabled is None and not sys.stderr.isatty():
        return None
    return tqdm(total=total, desc=desc, unit="px", leave=False)
