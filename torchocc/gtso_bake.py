"""The offline bakes of GTSO's tables (``python scripts/bake_gtso_lut.py`` writes
``torchocc/data/gtso_tables.npz``): the cone/lobe integral over the view angle, at normal incidence,
and the split-sum environment BRDF. The runtime (:mod:`torchocc.gtso`) only reads the tables."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import torch

from .ggx import alpha_from_roughness, g1, g2, reflect, reflected_samples, sample_vndf
from .gtso import _sobol

__all__ = ["bake_cone_lobe", "bake_cone_lobe_view", "bake_env_brdf", "save_tables"]


def bake_cone_lobe(size: int = 32, samples: int = 1 << 18, seed: int = 1, rows=None) -> torch.Tensor:
    """Bake ``S(cos α_v, β, r)``: the GGX lobe at normal incidence masked by a cone.

    Axes (each ``size`` points, inclusive ends): ``cos α_v`` in [0,1], ``β`` in [0,π], ``r`` in
    [0,1]. Returns ``(len(rows), size, size)`` float64 indexed ``[r, β, cos α_v]`` (all ``size``
    roughness rows by default). Deterministic: scrambled Sobol points with a fixed seed, the same
    directions for every cell of one ``r``. With the view along the normal the visible-normal
    samples' weights ``G2/G1`` (Heitz 2018) are ``f cos / pdf``, so
    ``S = Σ w·1[l·b >= cos α_v] / Σ w``, evaluated for all ``cos α_v`` at once by sorting.
    """
    u = _sobol(samples, seed)
    cos_av = torch.linspace(0.0, 1.0, size, dtype=torch.float64)
    beta = torch.linspace(0.0, math.pi, size, dtype=torch.float64)
    axis = torch.stack([torch.sin(beta), torch.zeros_like(beta), torch.cos(beta)], dim=-1)  # bent normals (size,3)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(samples, 3)
    r_values = torch.linspace(0.0, 1.0, size, dtype=torch.float64)
    rows = list(range(size)) if rows is None else list(rows)
    table = torch.empty(len(rows), size, size, dtype=torch.float64)
    for out_i, i in enumerate(rows):
        alpha = alpha_from_roughness(r_values[i])
        light, w = reflected_samples(v, alpha, u[:, 0], u[:, 1])
        for j in range(size):
            table[out_i, j] = _inside_fractions(light, w, axis[j], cos_av)
    return table


def _inside_fractions(light: torch.Tensor, w: torch.Tensor, axis: torch.Tensor, cos_av: torch.Tensor) -> torch.Tensor:
    """``Σ w·1[l·axis >= c] / Σ w`` for every cone cosine ``c`` in ``cos_av`` at once: the samples
    sorted by their dot product with the axis, the weights summed cumulatively."""
    dots = light @ axis
    order = torch.argsort(dots, descending=True)
    cum = torch.cat([torch.zeros(1, dtype=w.dtype), torch.cumsum(w[order], 0)])
    # number of samples with dot >= c: searchsorted on the ascending negated dots
    count = torch.searchsorted(-dots[order], -cos_av, right=True)
    return cum[count] / w.sum()


def bake_cone_lobe_view(size_r: int = 16, size_v: int = 16, size_b: int = 32, size_c: int = 32,
                        samples: int = 1 << 17, seed: int = 1, cells=None) -> torch.Tensor:
    """Bake ``S(r, θ_v, β, cos α_v)``: the GGX lobe for the view at angle ``θ_v`` from the normal,
    masked by a cone whose axis lies in the plane of incidence at angle ``β`` from the reflection
    vector, on the normal's side (docs/gtso.md, "The view angle").

    Axes (inclusive ends): ``r`` in [0,1] (``size_r``), ``θ_v`` in [0, π/2] (``size_v``), ``β`` in
    [0, π] (``size_b``), ``cos α_v`` in [0,1] (``size_c``). Returns ``(size_r, size_v, size_b,
    size_c)`` float64, or only the ``(r, θ_v)`` index pairs in ``cells`` (``(len(cells), size_b,
    size_c)``). Deterministic: scrambled Sobol points with a fixed seed, the same for every cell;
    visible-normal samples for the real view (Heitz 2018) with weights ``G2/G1`` (zero below the
    horizon), so ``S = Σ w·1[l·b >= cos α_v] / Σ w`` over the lobe's part above the horizon.
    """
    u = _sobol(samples, seed)
    cos_av = torch.linspace(0.0, 1.0, size_c, dtype=torch.float64)
    betas = torch.linspace(0.0, math.pi, size_b, dtype=torch.float64)
    r_values = torch.linspace(0.0, 1.0, size_r, dtype=torch.float64)
    t_values = torch.linspace(0.0, math.pi / 2, size_v, dtype=torch.float64)
    cells = [(i, j) for i in range(size_r) for j in range(size_v)] if cells is None else list(cells)
    out = torch.empty(len(cells), size_b, size_c, dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    for out_i, (i, j) in enumerate(cells):
        alpha = alpha_from_roughness(r_values[i])
        n_dot_v = torch.cos(t_values[j]).clamp_min(1e-4)
        sin_v = torch.sqrt(1.0 - n_dot_v * n_dot_v)
        v = torch.stack([sin_v, zero, n_dot_v]).expand(samples, 3)
        light, w = reflected_samples(v, alpha, u[:, 0], u[:, 1])
        # the mirror direction R and the normal made perpendicular to it (unit): the plane of incidence
        refl = torch.stack([-sin_v, zero, n_dot_v])
        toward_n = torch.stack([n_dot_v, zero, sin_v])
        axes = torch.cos(betas)[:, None] * refl + torch.sin(betas)[:, None] * toward_n  # (size_b, 3)
        for k in range(size_b):
            out[out_i, k] = _inside_fractions(light, w, axes[k], cos_av)
    if len(cells) == size_r * size_v and cells == [(i, j) for i in range(size_r) for j in range(size_v)]:
        return out.reshape(size_r, size_v, size_b, size_c)
    return out


def bake_env_brdf(size: int = 32, samples: int = 1 << 14, seed: int = 2) -> torch.Tensor:
    """Split-sum environment BRDF ``(A, B)`` with ``∫ f cos = F0·A + B`` (Karis 2013), height-
    correlated Smith. Axes: ``n·v`` in [0,1], ``r`` in [0,1] (inclusive). Returns ``(2, size, size)``
    indexed ``[A|B, r, n·v]``."""
    u = _sobol(samples, seed)
    out = torch.empty(2, size, size, dtype=torch.float64)
    for i, r in enumerate(torch.linspace(0.0, 1.0, size, dtype=torch.float64)):
        alpha = alpha_from_roughness(r)
        for j, nv in enumerate(torch.linspace(0.0, 1.0, size, dtype=torch.float64)):
            nv = nv.clamp_min(1e-4)
            v = torch.stack([torch.sqrt(1 - nv * nv), torch.zeros_like(nv), nv]).expand(samples, 3)
            h = sample_vndf(v, alpha, u[:, 0], u[:, 1])
            light = reflect(v, h)
            cos_l = light[:, 2]
            w = torch.where(cos_l > 0, g2(cos_l, nv.expand_as(cos_l), alpha) / g1(nv, alpha), 0.0)
            fc = (1.0 - (v * h).sum(-1).clamp(0, 1)) ** 5
            out[0, i, j] = (w * (1 - fc)).mean()
            out[1, i, j] = (w * fc).mean()
    return out


def save_tables(path: Path, cone_lobe: torch.Tensor, cone_lobe_3d: torch.Tensor, env: torch.Tensor) -> str:
    """Write the tables as a float16 ``.npz`` (atomically, byte-for-byte reproducible: fixed zip
    timestamps) and return the file's sha256."""
    import io as _io
    import zipfile

    from .io import atomic_write_bytes

    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, array in (("cone_lobe_view", cone_lobe), ("cone_lobe", cone_lobe_3d), ("env_brdf", env)):
            member = _io.BytesIO()
            np.save(member, np.ascontiguousarray(array.numpy().astype(np.float16)))
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


