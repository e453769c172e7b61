"""GTSO: specular occlusion from the bent visibility cone and the reflection lobe
(Jimenez et al. 2016, §7).

``S = ∫ V f_r cos / ∫ f_r cos``: the BRDF-weighted visibility, exact for a white dome when ``V``
is the true visibility (the paper's final form: the whole BRDF, D·G·cosines, inside the
integral, normalised by the unoccluded one). The visibility is modelled as a cone around the
bent normal with ``cos α_v = sqrt(1 − AO)`` (a cone's cosine-weighted AO is ``sin² α_v``).

Methods:

* ``cone_lobe`` (default): the GGX lobe (height-correlated Smith, α = r²) masked by the
  visibility cone, normalised by the unmasked lobe, baked into a 3-D table over
  ``(cos α_v, β, r)``, β the angle between the bent normal and the reflection vector, read with
  trilinear interpolation. The table is baked at normal incidence, where the lobe is
  symmetric about the reflection vector so that these three numbers determine the integral
  exactly; at oblique views the real lobe stretches and leans off-specular, an approximation
  measured against Monte Carlo in ``scripts/gtso_report.py``.
* ``cone_cone``: the reflection lobe as a cone, with the Oat & Sander (2007) smoothstep
  approximation of the cap intersection over the reflection cap's solid angle.
* ``cone_cone_exact``: the same with the exact cap-intersection solid angle.
* ``lagarde``: Lagarde & de Rousiers 2014, ``saturate((n·v + AO)^(2^(−16α − 1)) − 1 + AO)``.
* ``ao``: the AO itself.

The reflection-cone aperture of the cone/cone methods is ``cone_aperture="filament"``
(``cos α_s = 10^(−α²)``, what Filament and HDRP ship) or ``"uludag"``
(``α_s = acos(0.244^(1/(p+1)))``, ``p = 2/α² − 2``).
"""

from __future__ import annotations

import hashlib
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ._checks import check_same, check_shape, check_tensor, compute_dtype
from .camera import batch_intrinsics, prepare_normals, valid_depth, view_vectors
from .ggx import alpha_from_roughness, g1, g2, reflect, sample_vndf
from .options import APERTURES, METHODS, PIPELINE_OPTIONS

__all__ = ["METHODS", "APERTURES", "gtso", "GTSO", "env_brdf", "bake_cone_lobe", "bake_env_brdf", "load_tables",
           "cap_intersection", "cap_intersection_oat_sander", "reflection_cone_cos", "TABLE_FILE", "TABLE_SHA256"]


TABLE_FILE = Path(__file__).resolve().parent / "data" / "gtso_tables.npz"
# sha256 of the shipped tables; scripts/bake_gtso_lut.py prints it after a bake.
TABLE_SHA256 = "16c91fe5d0f365eb6462c2f527760cf2a6e6a13c3592ca3ce85b61e2d9e96085"


# ---------------------------------------------------------------------------------- bakes
def _sobol(n: int, seed: int) -> torch.Tensor:
    engine = torch.quasirandom.SobolEngine(dimension=2, scramble=True, seed=seed)
    return engine.draw(n, dtype=torch.float64)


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
    one = torch.ones(1, dtype=torch.float64)
    for out_i, i in enumerate(rows):
        alpha = alpha_from_roughness(r_values[i])
        h = sample_vndf(v, alpha, u[:, 0], u[:, 1])
        light = reflect(v, h)
        cos_l = light[:, 2]
        w = torch.where(cos_l > 0, g2(cos_l, torch.ones_like(cos_l), alpha) / g1(one, alpha), 0.0)
        total = w.sum()
        for j in range(size):
            dots = light @ axis[j]
            order = torch.argsort(dots, descending=True)
            sorted_dots = dots[order]
            cum = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(w[order], 0)])
            # number of samples with dot >= c: searchsorted on the ascending negated dots
            count = torch.searchsorted(-sorted_dots, -cos_av, right=True)
            table[out_i, j] = cum[count] / total
    return table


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


def save_tables(path: Path, cone_lobe: torch.Tensor, env: torch.Tensor) -> str:
    """Write the tables as a float16 ``.npz`` (atomically, byte-for-byte reproducible: fixed zip
    timestamps) and return the file's sha256."""
    import io as _io
    import zipfile

    from .io import atomic_write_bytes

    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, array in (("cone_lobe", cone_lobe), ("env_brdf", env)):
            member = _io.BytesIO()
            np.save(member, np.ascontiguousarray(array.numpy().astype(np.float16)))
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


@lru_cache(maxsize=4)
def _tables_cpu(path: str):
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: the GTSO tables are missing; rebuild them with python scripts/bake_gtso_lut.py")
    with np.load(p) as data:
        return torch.from_numpy(data["cone_lobe"].astype(np.float32)), torch.from_numpy(data["env_brdf"].astype(np.float32))


def load_tables(device=None, dtype=torch.float32, path: Path = TABLE_FILE):
    """The shipped ``(cone_lobe (S,S,S), env_brdf (2,S,S))`` tables on ``device``."""
    lobe, env = _tables_cpu(str(path))
    return lobe.to(device=device, dtype=dtype), env.to(device=device, dtype=dtype)


def _lookup3(table: torch.Tensor, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Trilinear read of ``table [z, y, x]`` at coordinates in [0,1] (``(B,1,H,W)`` each)."""
    b, _, h, w = x.shape
    grid = torch.stack([x, y, z], dim=-1).reshape(1, -1, 1, 1, 3) * 2.0 - 1.0
    out = F.grid_sample(table[None, None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(b, 1, h, w)


def _lookup2(table: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear read of ``table [C, y, x]`` at coordinates in [0,1] -> ``(B,C,H,W)``."""
    b, _, h, w = x.shape
    grid = torch.stack([x, y], dim=-1).reshape(1, b * h * w, 1, 2) * 2.0 - 1.0
    out = F.grid_sample(table[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(table.shape[0], b, h, w).permute(1, 0, 2, 3)


def env_brdf(n_dot_v: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
    """Split-sum scale and bias ``(B,2,H,W)``: ``∫ f cos = F0·A + B`` (baked, height-correlated Smith)."""
    work = compute_dtype(n_dot_v.dtype)
    _, env = load_tables(n_dot_v.device, work)
    out = _lookup2(env, n_dot_v.to(work).clamp(0, 1), roughness.to(work).clamp(0, 1))
    return out.to(n_dot_v.dtype)


# ---------------------------------------------------------------------------------- cones
def reflection_cone_cos(alpha: torch.Tensor, aperture: str = "filament") -> torch.Tensor:
    """Cosine of the reflection cone's half angle for GGX ``alpha``."""
    if aperture == "filament":
        # google/filament ambient_occlusion.fs SpecularAO_Cones: cos α_s = 2^(−3.321928 α²) = 10^(−α²)
        return torch.pow(10.0, -(alpha * alpha))
    # Uludag 2014 (GPU Pro 5): α_s = acos(0.244^(1/(p+1))), Phong exponent p = 2/α² − 2
    p = 2.0 / (alpha * alpha).clamp_min(1e-8) - 2.0
    return torch.pow(torch.full_like(alpha, 0.244), 1.0 / (p + 1.0))


def cap_intersection(cos1: torch.Tensor, cos2: torch.Tensor, cos_d: torch.Tensor) -> torch.Tensor:
    """Exact solid angle of the intersection of two spherical caps (half angles θ1, θ2 <= π/2,
    axes ``d`` apart), after Tovchigrechko & Vakser 2001 / Mazonka 2012:
    ``2[π − acos((cos d − c1 c2)/(s1 s2)) − c1 acos((c2 − cos d c1)/(sin d s1)) − c2 acos((c1 − cos d c2)/(sin d s2))]``."""
    eps = 1e-7
    c1, c2, cd = cos1.clamp(-1, 1), cos2.clamp(-1, 1), cos_d.clamp(-1, 1)
    t1, t2, d = torch.acos(c1), torch.acos(c2), torch.acos(cd)
    s1, s2, sd = torch.sin(t1).clamp_min(eps), torch.sin(t2).clamp_min(eps), torch.sin(d).clamp_min(eps)
    a = torch.acos(((cd - c1 * c2) / (s1 * s2)).clamp(-1, 1))
    b = torch.acos(((c2 - cd * c1) / (sd * s1)).clamp(-1, 1))
    c = torch.acos(((c1 - cd * c2) / (sd * s2)).clamp(-1, 1))
    partial = 2.0 * (math.pi - a - c1 * b - c2 * c)
    smaller = 2.0 * math.pi * (1.0 - torch.maximum(c1, c2))
    out = torch.where(d <= (t1 - t2).abs(), smaller, partial)
    out = torch.where(d >= t1 + t2, torch.zeros_like(out), out)
    return out.clamp_min(0.0)


def cap_intersection_oat_sander(cos1: torch.Tensor, cos2: torch.Tensor, cos_d: torch.Tensor) -> torch.Tensor:
    """Oat & Sander 2007 smoothstep approximation of the cap intersection (as HDRP and Filament ship)."""
    r1, r2, d = torch.acos(cos1.clamp(-1, 1)), torch.acos(cos2.clamp(-1, 1)), torch.acos(cos_d.clamp(-1, 1))
    lo, hi = (r1 - r2).abs(), r1 + r2
    area = 2.0 * math.pi * (1.0 - torch.maximum(cos1, cos2))
    x = (1.0 - (d - lo) / (hi - lo).clamp_min(1e-7)).clamp(0, 1)
    smooth = x * x * (3.0 - 2.0 * x)
    out = torch.where(d <= lo, area, area * smooth)
    return torch.where(d >= hi, torch.zeros_like(out), out)


# ---------------------------------------------------------------------------------- runtime
def gtso(
    visibility: torch.Tensor,
    bent_normal: torch.Tensor,
    normal: torch.Tensor,
    roughness: torch.Tensor,
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    method: str = "cone_lobe",
    cone_aperture: str = "filament",
    normalize: bool = True,
) -> torch.Tensor:
    """Specular occlusion ``(B,1,H,W)`` in [0,1] (1 at background pixels).

    Args:
        visibility: ``(B,1,H,W)`` cosine-weighted AO (e.g. GTAO's).
        bent_normal: ``(B,3,H,W)`` view-space bent normal (the visibility cone's axis).
        normal: ``(B,3,H,W)`` view-space shading normal.
        roughness: ``(B,1,H,W)`` perceptual roughness (GGX α = r²).
        depth: ``(B,1,H,W)`` view-space depth (background where 0/inf).
        intrinsics: ``(B,3,3)`` or ``(3,3)``.
        method: one of :data:`METHODS`.
        cone_aperture: reflection-cone aperture of the cone/cone methods (:data:`APERTURES`).
        normalize: divide the cone methods by the same model evaluated for the normal's open
            hemisphere (cone of 90 degrees around ``N``), as Blender does for cone/cone: the lobe's
            part below the horizon is then not counted as occluded, and an unoccluded pixel
            (AO = 1, bent normal = normal) is exactly 1.
    """
    PIPELINE_OPTIONS["gtso_method"].check(method, "method", "gtso: ")
    PIPELINE_OPTIONS["gtso_cone_aperture"].check(cone_aperture, "cone_aperture", "gtso: ")
    for t, name in ((visibility, "visibility"), (bent_normal, "bent_normal"), (normal, "normal"), (roughness, "roughness"),
                    (depth, "depth")):
        check_tensor(t, name)
    sizes = check_shape(depth, ["B", "1", "H", "W"], "depth")
    check_same(sizes, check_shape(visibility, ["B", "1", "H", "W"], "visibility"), "visibility", "depth")
    check_same(sizes, check_shape(bent_normal, ["B", "3", "H", "W"], "bent_normal"), "bent_normal", "depth")
    check_same(sizes, check_shape(normal, ["B", "3", "H", "W"], "normal"), "normal", "depth")
    check_same(sizes, check_shape(roughness, ["B", "1", "H", "W"], "roughness"), "roughness", "depth")
    out_dtype = visibility.dtype
    work = compute_dtype(out_dtype)
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=depth.device, dtype=work)
    ao = torch.nan_to_num(visibility.to(work), nan=1.0).clamp(0.0, 1.0)
    rough = torch.nan_to_num(roughness.to(work), nan=0.5).clamp(0.0, 1.0)
    view = view_vectors(k, h, w)
    n = prepare_normals(normal.to(work), depth.to(work), k)
    n_dot_v = (n * view).sum(1, keepdim=True).clamp(0.0, 1.0)
    refl = 2.0 * n_dot_v * n - view
    refl = refl / refl.norm(dim=1, keepdim=True).clamp_min(1e-12)
    bent = torch.nan_to_num(bent_normal.to(work))
    blen = bent.norm(dim=1, keepdim=True)
    bent = torch.where(blen > 1e-6, bent / blen.clamp_min(1e-12), n)  # degenerate bent normal: the normal
    cos_beta = (bent * refl).sum(1, keepdim=True).clamp(-1.0, 1.0)
    cos_av = torch.sqrt((1.0 - ao).clamp_min(0.0))
    alpha = alpha_from_roughness(rough)
    if method == "ao":
        so = ao
    elif method == "lagarde":
        # Lagarde & de Rousiers 2014 (Moving Frostbite to PBR §4.10.2), roughness argument α
        so = (torch.pow((n_dot_v + ao).clamp_min(0.0), torch.exp2(-16.0 * alpha - 1.0)) - 1.0 + ao)
    elif method in ("cone_cone", "cone_cone_exact"):
        cos_s = reflection_cone_cos(alpha, cone_aperture).clamp(0.0, 1.0 - 1e-6)
        cap_fn = cap_intersection if method == "cone_cone_exact" else cap_intersection_oat_sander
        cap = cap_fn(cos_av, cos_s, cos_beta)
        if normalize:
            so = cap / cap_fn(torch.zeros_like(cos_av), cos_s, n_dot_v).clamp_min(1e-12)
        else:
            so = cap / (2.0 * math.pi * (1.0 - cos_s))
    else:
        lobe, _ = load_tables(depth.device, work)
        so = _lookup3(lobe, cos_av, torch.acos(cos_beta) / math.pi, rough)
        if normalize:
            # cos(angle(N, R)) = n·R = n·v for a mirror reflection
            so = so / _lookup3(lobe, torch.zeros_like(cos_av), torch.acos(n_dot_v) / math.pi, rough).clamp_min(1e-6)
    so = torch.nan_to_num(so, nan=1.0).clamp(0.0, 1.0)
    so = torch.where(valid_depth(depth), so, torch.ones_like(so))
    return so.to(out_dtype)


class GTSO(nn.Module):
    """Module form of :func:`gtso`."""

    def __init__(self, method: str = "cone_lobe", cone_aperture: str = "filament", normalize: bool = True) -> None:
        super().__init__()
        PIPELINE_OPTIONS["gtso_method"].check(method, "method", "GTSO: ")
        PIPELINE_OPTIONS["gtso_cone_aperture"].check(cone_aperture, "cone_aperture", "GTSO: ")
        self.method, self.cone_aperture, self.normalize = method, cone_aperture, normalize

    def forward(self, visibility, bent_normal, normal, roughness, depth, intrinsics) -> torch.Tensor:
        return gtso(visibility, bent_normal, normal, roughness, depth, intrinsics, method=self.method,
                    cone_aperture=self.cone_aperture, normalize=self.normalize)

    def extra_repr(self) -> str:
        return f"method={self.method!r}, cone_aperture={self.cone_aperture!r}, normalize={self.normalize}"
