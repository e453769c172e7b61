"""GTSO: specular occlusion from the bent visibility cone and the reflection lobe
(Jimenez et al. 2016, §7).

``S = ∫ V f_r cos / ∫ f_r cos``: the BRDF-weighted visibility, exact for a white dome when ``V``
is the true visibility (the paper's final form: the whole BRDF, D·G·cosines, inside the
integral, normalised by the unoccluded one). The visibility is modelled as a cone around the
bent normal with ``cos α_v = sqrt(1 − AO)`` (a cone's cosine-weighted AO is ``sin² α_v``).

Methods:

* ``cone_lobe`` (default): the GGX lobe (height-correlated Smith, α = r²) for the pixel's view
  masked by the visibility cone, from a 4-D table over ``(r, θ_v, β, cos α_v)``: the view angle,
  β the angle between the bent normal and the reflection vector, the cone's axis taken in the
  plane of incidence (docs/gtso.md, "The view angle"); quadrilinear interpolation.
* ``cone_lobe_3d``: the paper's 3-D table of the same integral at normal incidence, where the
  lobe is symmetric about the reflection vector, over ``(cos α_v, β, r)``.
* ``bitmask``: no cone: the GGX lobe sampled per pixel and integrated over the visibility of each
  of GTAO's slices (``gtao(..., return_slices=True)``: horizons, the bitmask's sectors and one
  slice through the mirror direction; docs/gtso.md, "Specular occlusion from the slices").
* ``cone_cone``: the reflection lobe as a cone, with the Oat & Sander (2007) smoothstep
  approximation of the cap intersection over the reflection cap's solid angle.
* ``cone_cone_exact``: the same with the exact cap-intersection solid angle.
* ``lagarde``: Lagarde & de Rousiers 2014, ``saturate((n·v + AO)^(2^(−16α − 1)) − 1 + AO)``.
* ``ao``: the AO itself.

The tables are baked offline by :mod:`torchocc.gtso_bake` (``python scripts/bake_gtso_lut.py``).
The reflection-cone aperture of the cone/cone methods is ``cone_aperture="filament"``
(``cos α_s = 10^(−α²)``, what Filament and HDRP ship) or ``"uludag"``
(``α_s = acos(0.244^(1/(p+1)))``, ``p = 2/α² − 2``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import _kernel_frame
from ._checks import InputError, check_same, check_shape, check_tensor, compute_dtype
from .camera import batch_intrinsics, channel_norm, prepare_normals, valid_depth, view_vectors
from .ggx import alpha_from_roughness, orthonormal_basis, reflected_samples
from .options import APERTURES, GTAO_OPTIONS, METHODS, PIPELINE_OPTIONS, defaults

_P = defaults(PIPELINE_OPTIONS)  # the defaults of gtso() and GTSO are the options table's
_BACKEND = GTAO_OPTIONS["backend"]  # gtso's backend is gtao's option of that name

__all__ = ["METHODS", "APERTURES", "gtso", "GTSO", "env_brdf", "load_tables", "Tables",
           "cap_intersection", "cap_intersection_oat_sander", "reflection_cone_cos", "TABLE_FILE", "TABLE_SHA256"]


TABLE_FILE = Path(__file__).resolve().parent / "data" / "gtso_tables.npz"
# sha256 of the shipped tables; scripts/bake_gtso_lut.py prints it after a bake.
TABLE_SHA256 = "fe48792b1eee4c30d0496f6bcdd3eab6ec0fe21af8cb934f8b0d3cb4d530b1f0"


def _sobol(n: int, seed: int) -> torch.Tensor:
    """``n`` scrambled Sobol points in the unit square (the bakes' and the lobe samples' one sequence)."""
    engine = torch.quasirandom.SobolEngine(dimension=2, scramble=True, seed=seed)
    return engine.draw(n, dtype=torch.float64)


class Tables(NamedTuple):
    """The shipped GTSO tables (float32 on load)."""

    cone_lobe: torch.Tensor  # (r, θ_v, β, cos α_v): the lobe for the real view (method cone_lobe)
    cone_lobe_3d: torch.Tensor  # (r, β, cos α_v): the lobe at normal incidence (method cone_lobe_3d)
    env_brdf: torch.Tensor  # (A|B, r, n·v): the split-sum environment BRDF


@lru_cache(maxsize=4)
def _tables_cpu(path: str) -> Tables:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: the GTSO tables are missing; rebuild them with python scripts/bake_gtso_lut.py")
    with np.load(p) as data:
        if "cone_lobe_view" not in data:
            raise FileNotFoundError(f"{p}: no cone_lobe_view table (an old file?); rebuild it with python scripts/bake_gtso_lut.py")
        return Tables(*(torch.from_numpy(data[key].astype(np.float32)) for key in ("cone_lobe_view", "cone_lobe", "env_brdf")))


def load_tables(device=None, dtype=torch.float32, path: Path = TABLE_FILE) -> Tables:
    """The shipped tables (:class:`Tables`) on ``device``."""
    return Tables(*(t.to(device=device, dtype=dtype) for t in _tables_cpu(str(path))))


def _lookup4(table: torch.Tensor, coords) -> torch.Tensor:
    """Quadrilinear read of ``table [a, b, c, d]`` at four coordinates in [0,1] (same shape each)."""
    shape = coords[0].shape
    base, frac = [], []
    for axis, c in enumerate(coords):
        n = table.shape[axis]
        x = c.reshape(-1).clamp(0.0, 1.0) * (n - 1)
        i = x.floor().clamp(max=n - 2)
        base.append(i.long() * table.stride(axis))
        frac.append(x - i)
    flat = table.reshape(-1)
    out = torch.zeros_like(frac[0])
    for corner in range(16):
        offset, weight = 0, 1.0
        for axis in range(4):
            if (corner >> axis) & 1:
                offset, weight = offset + base[axis] + table.stride(axis), weight * frac[axis]
            else:
                offset, weight = offset + base[axis], weight * (1.0 - frac[axis])
        out = out + weight * flat[offset]
    return out.reshape(shape)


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
    env = load_tables(n_dot_v.device, work).env_brdf
    out = _lookup2(env, n_dot_v.to(work).clamp(0, 1), roughness.to(work).clamp(0, 1))
    return out.to(n_dot_v.dtype)


# ---------------------------------------------------------------------------------- cones
def _acos(x: torch.Tensor) -> torch.Tensor:
    """``acos(clamp(x, -1, 1))`` whose gradient stays finite: at +-1 the arc cosine's derivative is
    infinite (a normal facing the camera, a cone around its own axis), and times the zero of a
    mask or a clamp that made the gradient NaN. The gradient is taken from within ``1e-6`` of the
    ends; the value is the arc cosine's (to an ulp where the two differ)."""
    x = x.clamp(-1.0, 1.0)
    if not (torch.is_grad_enabled() and x.requires_grad):
        return torch.acos(x)
    inner = x.clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    return torch.acos(inner) + (torch.acos(x) - torch.acos(inner)).detach()


def _sqrt0(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))`` whose gradient stays finite at 0 (an unoccluded pixel's ``1 - ao``), as
    :func:`_acos`."""
    x = x.clamp_min(0.0)
    if not (torch.is_grad_enabled() and x.requires_grad):
        return torch.sqrt(x)
    inner = x.clamp_min(1e-12)
    return torch.sqrt(inner) + (torch.sqrt(x) - torch.sqrt(inner)).detach()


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
    t1, t2, d = _acos(c1), _acos(c2), _acos(cd)
    s1, s2, sd = torch.sin(t1).clamp_min(eps), torch.sin(t2).clamp_min(eps), torch.sin(d).clamp_min(eps)
    a = _acos((cd - c1 * c2) / (s1 * s2))
    b = _acos((c2 - cd * c1) / (sd * s1))
    c = _acos((c1 - cd * c2) / (sd * s2))
    partial = 2.0 * (math.pi - a - c1 * b - c2 * c)
    smaller = 2.0 * math.pi * (1.0 - torch.maximum(c1, c2))
    out = torch.where(d <= (t1 - t2).abs(), smaller, partial)
    out = torch.where(d >= t1 + t2, torch.zeros_like(out), out)
    return out.clamp_min(0.0)


def cap_intersection_oat_sander(cos1: torch.Tensor, cos2: torch.Tensor, cos_d: torch.Tensor) -> torch.Tensor:
    """Oat & Sander 2007 smoothstep approximation of the cap intersection (as HDRP and Filament ship)."""
    r1, r2, d = _acos(cos1), _acos(cos2), _acos(cos_d)
    lo, hi = (r1 - r2).abs(), r1 + r2
    area = 2.0 * math.pi * (1.0 - torch.maximum(cos1, cos2))
    x = (1.0 - (d - lo) / (hi - lo).clamp_min(1e-7)).clamp(0, 1)
    smooth = x * x * (3.0 - 2.0 * x)
    out = torch.where(d <= lo, area, area * smooth)
    return torch.where(d >= hi, torch.zeros_like(out), out)


# ---------------------------------------------------------------------------------- slices
LOBE_SAMPLES = _P["gtso_lobe_samples"]  # reflection-lobe samples per pixel of method="bitmask" (docs/gtso.md)


@lru_cache(maxsize=8)
def _lobe_points(count: int, seed: int) -> torch.Tensor:
    return _sobol(count, seed)


def _own_measure(c: torch.Tensor, n_dot_l: torch.Tensor, n_dot_v: torch.Tensor, weighting: str) -> torch.Tensor:
    """The cumulative measure ``u`` of unit directions in their own half slice (the plane of ``V``
    and their azimuth), from their cosines to ``V`` and to the normal and the normal's cosine to
    ``V``: the slice integral from ``V`` to them over the one from ``V`` to the tangent plane
    (docs/gtso.md; the estimator's sectors use the same measure)."""
    sin_t = _sqrt0(1.0 - c * c)
    x_g = n_dot_v.expand_as(c)
    if weighting == "uniform":
        y_g = (n_dot_l - c * x_g) / sin_t.clamp_min(1e-12)  # the normal's component along the azimuth
        sin_g = y_g / torch.sqrt(x_g * x_g + y_g * y_g).clamp_min(1e-12)
        return ((1.0 - c) / (1.0 + sin_g).clamp_min(1e-12)).clamp(0.0, 1.0)
    # The ratio below is homogeneous in the normal's two components in the slice (cos_g, sin_g) =
    # (x_g, y_g) / |n_s|, with y_g = (n.l - c n.v) / sin_t, and gamma is their angle: scaled by
    # sin_t |n_s| they are (n.v sin_t, n.l - c n.v), with no square root or division
    x, y = x_g * sin_t, n_dot_l - c * x_g
    gamma = torch.atan2(y, x)
    theta = _acos(c)
    covered = 0.5 * x * sin_t * sin_t + 0.5 * y * (theta - sin_t * c)
    edge = 0.25 * (2.0 * x + (2.0 * gamma + math.pi) * y)
    return (covered / edge.clamp_min(torch.finfo(c.dtype).tiny)).clamp(0.0, 1.0)


def _slice_visible(part: dict, j: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Whether half slice ``j (P,K)`` sees the directions at measure ``u (P,K)``."""
    horizon = part["horizon"].gather(1, j)
    visible = (u < horizon) | (horizon >= 1.0)
    if part["sectors"] is not None:
        n = part["count"]
        bit = torch.floor(u * n).to(torch.int64).clamp(0, n - 1)
        visible = visible & (((part["sectors"].gather(1, j) >> bit) & 1) == 0)
    return visible


def _slices_chunk(fields: dict, n: torch.Tensor, view: torch.Tensor, alpha: torch.Tensor, u_pts: torch.Tensor, halves: int,
                  weighting: str) -> torch.Tensor:
    """:func:`_slices_so` of one chunk of pixels: ``S`` per row."""
    t1, t2 = orthonormal_basis(n)
    t0 = fields["tangent"]
    # the view-space axes every sample is measured against: V, t_0, t_0 turned by +90 degrees
    # of azimuth, and the incidence slice's e_x (the normal made perpendicular to V), e_y
    e_x = n - (n * view).sum(-1, keepdim=True) * view
    e_x = e_x / e_x.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axes = torch.stack([view, t0, torch.linalg.cross(t0, view, dim=-1), e_x, torch.linalg.cross(e_x, view, dim=-1)], dim=-1)
    frame = torch.stack([t1, t2, n], dim=1)  # (P,3,3): rows are the local frame's axes
    to_axes = frame @ axes  # (P,3,5): each local axis's components along the five view-space axes
    v_local = torch.stack([(view * t1).sum(-1), (view * t2).sum(-1), (view * n).sum(-1).clamp_min(1e-4)], dim=-1)
    v_local = (v_local / v_local.norm(dim=-1, keepdim=True))[:, None, :]  # (P,1,3)
    light, w = reflected_samples(v_local, alpha[:, None], u_pts[:, 0], u_pts[:, 1])  # (P,K,3), local frame
    dots = torch.bmm(light, to_axes)  # (P,K,5)
    c = dots[..., 0]
    u = _own_measure(c, light[..., 2], (n * view).sum(-1, keepdim=True), weighting)
    psi = torch.atan2(dots[..., 2], dots[..., 1])
    # the nearest half slice: each stands for the wedge of azimuths around it, as in the AO's
    # quadrature (docs/gtso.md)
    x = torch.remainder(psi, 2.0 * math.pi) * (halves / (2.0 * math.pi))
    j = torch.round(x)
    vis = _slice_visible(fields, j.to(torch.int64) % halves, u)
    if fields["incidence_horizon"] is not None:
        # the slice in the plane of V and N, where it is nearer in azimuth than every other
        psi_i = torch.atan2(dots[..., 4], dots[..., 3]).abs()
        far = psi_i > 0.5 * math.pi
        nearer = torch.where(far, math.pi - psi_i, psi_i) < (x - j).abs() * (2.0 * math.pi / halves)
        plane = {"horizon": fields["incidence_horizon"], "sectors": fields["incidence_sectors"], "count": fields["count"]}
        vis = torch.where(nearer, _slice_visible(plane, far.to(torch.int64), u), vis)
    vis = vis.to(w.dtype)
    total = w.sum(-1)
    return torch.where(total > 0, (w * vis).sum(-1) / total.clamp_min(1e-30), torch.ones_like(total))


def _slices_so(slices: dict, n: torch.Tensor, view: torch.Tensor, rough: torch.Tensor, count: int, chunk: int) -> torch.Tensor:
    """``S = Σ w V / Σ w`` over ``count`` GGX lobe samples per pixel (rows ``(P, ·)``). Each sample
    is placed in its own azimuth's half slice by its measure ``u`` and seen through the half slice
    nearest in azimuth (docs/gtso.md, "Specular occlusion from the slices")."""
    u_pts = _lobe_points(count, 3).to(device=n.device, dtype=n.dtype)
    alpha = alpha_from_roughness(rough)
    halves = slices["horizon"].shape[1]
    out = torch.empty(n.shape[0], dtype=n.dtype, device=n.device)
    for p0 in range(0, n.shape[0], chunk):
        p1 = min(p0 + chunk, n.shape[0])
        part = {key: (value[p0:p1] if isinstance(value, torch.Tensor) else value) for key, value in slices.items()}
        out[p0:p1] = _slices_chunk(part, n[p0:p1], view[p0:p1], alpha[p0:p1], u_pts, halves, slices["weighting"])
    return out


# ---------------------------------------------------------------------------------- runtime
def _from_cone(method: str, visibility, bent_normal, n, view, rough, depth, cone_aperture: str, normalize: bool,
               work) -> torch.Tensor:
    """The specular occlusion of the visibility cone (axis the bent normal, ``cos α_v = sqrt(1 - AO)``)
    by ``method``, before clamping (docs/gtso.md)."""
    ao = torch.nan_to_num(visibility.to(work), nan=1.0).clamp(0.0, 1.0)
    n_dot_v = (n * view).sum(1, keepdim=True).clamp(0.0, 1.0)
    refl = 2.0 * n_dot_v * n - view
    refl = refl / channel_norm(refl).clamp_min(1e-12)
    bent = torch.nan_to_num(bent_normal.to(work))
    blen = channel_norm(bent)
    bent = torch.where(blen > 1e-6, bent / blen.clamp_min(1e-12), n)  # degenerate bent normal: the normal
    cos_beta = (bent * refl).sum(1, keepdim=True).clamp(-1.0, 1.0)
    cos_av = _sqrt0(1.0 - ao)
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
    elif method == "cone_lobe_3d":
        lobe = load_tables(depth.device, work).cone_lobe_3d
        so = _lookup3(lobe, cos_av, _acos(cos_beta) / math.pi, rough)
        if normalize:
            # cos(angle(N, R)) = n·R = n·v for a mirror reflection
            so = so / _lookup3(lobe, torch.zeros_like(cos_av), _acos(n_dot_v) / math.pi, rough).clamp_min(1e-6)
    else:
        lobe = load_tables(depth.device, work).cone_lobe
        theta_v = _acos(n_dot_v) / (0.5 * math.pi)
        so = _lookup4(lobe, [rough, theta_v, _acos(cos_beta) / math.pi, cos_av])
        if normalize:
            # the open hemisphere: the cone of 90 degrees around N, at β = angle(N, R) = θ_v, in the
            # plane of incidence like every cone of the table
            so = so / _lookup4(lobe, [rough, theta_v, _acos(n_dot_v) / math.pi, torch.zeros_like(cos_av)]).clamp_min(1e-6)
    return so


def gtso(
    visibility: torch.Tensor,
    bent_normal: torch.Tensor,
    normal: torch.Tensor,
    roughness: torch.Tensor,
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    method: str = _P["gtso_method"],
    cone_aperture: str = _P["gtso_cone_aperture"],
    normalize: bool = _P["gtso_normalize"],
    slices=None,
    lobe_samples: int = _P["gtso_lobe_samples"],
    backend: str = _BACKEND.default,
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
        slices: ``method="bitmask"`` only: the :class:`torchocc.gtao.SliceVisibility` of
            ``gtao(..., return_slices=True)`` for the same depth, normals and intrinsics
            (``visibility`` and ``bent_normal`` may then be ``None``).
        lobe_samples: ``method="bitmask"``: reflection-lobe samples per pixel (the same
            deterministic set at every pixel).
        backend: ``method="bitmask"``: what integrates the lobe over the slices, as gtao's option
            of that name: ``"kernel"`` (Dr.Jit, docs/kernel.md), ``"torch"`` (tensor ops, the
            reference and the differentiable path), ``"auto"`` the kernel where it runs and no
            input requires grad.
    """
    PIPELINE_OPTIONS["gtso_method"].check(method, "method", "gtso: ")
    PIPELINE_OPTIONS["gtso_cone_aperture"].check(cone_aperture, "cone_aperture", "gtso: ")
    _BACKEND.check(backend, "backend", "gtso: ")
    from_slices = method == "bitmask"
    inputs = [(normal, "normal"), (roughness, "roughness"), (depth, "depth")]
    if not from_slices or visibility is not None:
        inputs.append((visibility, "visibility"))
    if not from_slices or bent_normal is not None:
        inputs.append((bent_normal, "bent_normal"))
    for t, name in inputs:
        check_tensor(t, name)
    sizes = check_shape(depth, ["B", "1", "H", "W"], "depth")
    channels = {"visibility": "1", "bent_normal": "3", "normal": "3", "roughness": "1"}
    for t, name in inputs:
        if name != "depth":
            check_same(sizes, check_shape(t, ["B", channels[name], "H", "W"], name), name, "depth")
    out_dtype = normal.dtype if visibility is None else visibility.dtype
    work = compute_dtype(out_dtype)
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=depth.device, dtype=work)
    # (the normal policy in a kernel where gtso's kernels run: docs/kernel.md, "The frame's checks and normals")
    n = _kernel_frame.unit_normals(normal.to(work), depth.to(work), k) if _kernel_frame.runs(backend, depth) else None
    n = prepare_normals(normal.to(work), depth.to(work), k) if n is None else n
    if from_slices:  # (the kernel takes the roughness as given, and the view vectors from k)
        so = _gtso_from_slices(slices, n, k, roughness.to(work), depth, int(lobe_samples), backend)
        return so.to(out_dtype)
    view = view_vectors(k, h, w)
    so = _from_cone(method, visibility, bent_normal, n, view, _usable(roughness.to(work)), depth, cone_aperture,
                    normalize, work)
    so = torch.nan_to_num(so, nan=1.0).clamp(0.0, 1.0)
    so = torch.where(valid_depth(depth), so, torch.ones_like(so))
    return so.to(out_dtype)


def _usable(rough: torch.Tensor) -> torch.Tensor:
    """The roughness gtso reads: NaN as 0.5, clamped into [0, 1] (the GTSO kernel does the same
    per pixel)."""
    return torch.nan_to_num(rough, nan=0.5).clamp(0.0, 1.0)


def _gtso_from_slices(slices, n, k, rough, depth, lobe_samples: int, backend: str = _BACKEND.default) -> torch.Tensor:
    """``method="bitmask"``: the lobe integrated over each pixel's slices (docs/gtso.md), by the
    kernel (torchocc/_kernel_gtso.py) or by tensor ops (:func:`_slices_so`). ``rough`` as given
    (:func:`_usable` makes it usable), ``k (B,3,3)``. In the kernel the roughness's policy, the
    view vectors and the surface mask are computed per pixel, with no full-size torch operation
    between the kernels (docs/kernel.md, "Two thread pools on one machine")."""
    from ._kernel import use_kernel
    from .gtao import SliceVisibility

    if not isinstance(slices, SliceVisibility):
        raise InputError("gtso(method='bitmask'): slices: expected the SliceVisibility of "
                         f"gtao(..., return_slices=True), got {type(slices).__name__}")
    if lobe_samples < 1:
        raise InputError(f"gtso: lobe_samples = {lobe_samples}: expected >= 1")
    b, _, h, w = depth.shape
    if tuple(slices.horizon.shape[-2:]) != (h, w) or slices.horizon.shape[0] != b:
        raise InputError(f"gtso: slices: {tuple(slices.horizon.shape)} per half slice, but depth is {tuple(depth.shape)} "
                         "(the slices must come from gtao on the same G-buffer, at the same resolution)")
    work = n.dtype
    if use_kernel(backend, False, n, rough, slices.horizon, caller="gtso", what="the lobe over the slices"):
        from . import _kernel_gtso

        def field(x):
            return None if x is None else (x.to(n.device) if x.dtype == torch.int64 else x.to(device=n.device, dtype=work))

        so = _kernel_gtso.slices_so(
            field(slices.tangent), field(slices.horizon), field(slices.sectors), field(slices.incidence_horizon),
            field(slices.incidence_sectors), slices.sector_count, slices.weighting, n, k, rough,
            depth.to(device=n.device, dtype=work), _lobe_points(lobe_samples, 3))
        if slices.filter_shift is None:
            return so
        from .resample import tile_filter_parts

        # (the kernel wrote 1 off the surfaces, which the filter's kernel keeps there: no torch pass
        # resets them; the clip as the filter writes)
        return tile_filter_parts([so], depth.to(work), n, size=4, shift=slices.filter_shift, backend="kernel",
                                 clamp_first=True)[0]
    valid = valid_depth(depth)[:, 0]  # (B,H,W)
    view = view_vectors(k, h, w)
    rough = _usable(rough)

    def rows(x):
        if x is None:
            return None
        x = x.to(device=n.device) if x.dtype == torch.int64 else x.to(device=n.device, dtype=work)
        return x.permute(0, 2, 3, 1)[valid]

    fields = {key: rows(getattr(slices, key)) for key in ("tangent", "horizon", "sectors", "incidence_horizon",
                                                            "incidence_sectors")}
    fields.update(count=slices.sector_count, weighting=slices.weighting)
    values = _slices_so(fields, rows(n), rows(view), rows(rough)[:, 0], lobe_samples, max(1, (1 << 18) // lobe_samples))
    so = torch.ones(b, h, w, dtype=work, device=n.device)
    so[valid] = values
    return _filtered_like_the_estimate(so[:, None], slices, depth, n, valid)


def _filtered_like_the_estimate(so, slices, depth, n, valid) -> torch.Tensor:
    """The torch path's: where the estimator averaged its AO over the 4x4 tile, the same average
    of ``so`` by tensor ops (the kernel path filters in the filter's kernel, in
    :func:`_gtso_from_slices`)."""
    if slices.filter_shift is not None:
        from .resample import tile_filter

        so = tile_filter(so, depth.to(n.dtype), n, size=4, shift=slices.filter_shift, backend="torch")
        so = torch.where(valid[:, None], so, torch.ones_like(so))
    return so.clamp(0.0, 1.0)


class GTSO(nn.Module):
    """Module form of :func:`gtso`."""

    def __init__(self, method: str = _P["gtso_method"], cone_aperture: str = _P["gtso_cone_aperture"],
                 normalize: bool = _P["gtso_normalize"], lobe_samples: int = _P["gtso_lobe_samples"],
                 backend: str = _BACKEND.default) -> None:
        super().__init__()
        PIPELINE_OPTIONS["gtso_method"].check(method, "method", "GTSO: ")
        PIPELINE_OPTIONS["gtso_cone_aperture"].check(cone_aperture, "cone_aperture", "GTSO: ")
        PIPELINE_OPTIONS["gtso_lobe_samples"].check(lobe_samples, "lobe_samples", "GTSO: ")
        _BACKEND.check(backend, "backend", "GTSO: ")
        self.method, self.cone_aperture, self.normalize, self.lobe_samples = method, cone_aperture, normalize, lobe_samples
        self.backend = backend

    def forward(self, visibility, bent_normal, normal, roughness, depth, intrinsics, slices=None) -> torch.Tensor:
        return gtso(visibility, bent_normal, normal, roughness, depth, intrinsics, method=self.method,
                    cone_aperture=self.cone_aperture, normalize=self.normalize, slices=slices,
                    lobe_samples=self.lobe_samples, backend=self.backend)

    def extra_repr(self) -> str:
        return (f"method={self.method!r}, cone_aperture={self.cone_aperture!r}, normalize={self.normalize}, "
                f"lobe_samples={self.lobe_samples}, backend={self.backend!r}")
