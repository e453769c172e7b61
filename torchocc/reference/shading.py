"""Embree ground truth of lit frames and of the SH transfer (docs/ground_truth.md, "Lit frames").

Rays leave each pixel's primary-hit point on the mesh (as :func:`raytraced_ao`'s do) and carry the
environment's radiance when they escape, with the same meaning of the radius as for GTAO: a ray
that travels farther than ``radius`` without a hit escapes to the light.

* diffuse: Lambert, ``albedo (1 - metalness) / pi * ∫ L_in cos``, cosine-sampled; with ``bounces``
  the rays that hit continue as diffuse paths over the faces' albedos (as
  :func:`raytraced_ao`'s ``bounces`` do), so the frame includes interreflections;
* specular: GGX with Schlick's Fresnel, ``∫ L_in f cos`` with visible-normal samples
  (:mod:`torchocc.reference.ggx`); a lobe ray that hits geometry brings nothing (the quantity
  that specular occlusion models), with or without ``bounces``.

Everything here is its own code: the lat-long read of the light's radiance map and the SH basis
are written again in numpy, so that a convention error in :mod:`torchocc.shading` or
:mod:`torchocc.sh` shows up as a disagreement.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from .._checks import InputError
from .raytrace import _FAR, _cosine_world, _offset, _surface_points, _trace_paths
from .sampling import orthonormal_basis, progress_bar, sobol_uniforms

__all__ = ["raytraced_shading", "raytraced_transfer", "latlong_radiance", "sh_basis"]


def latlong_radiance(image: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``(N,3)``: bilinear read of a lat-long map ``(3,H,W)`` (docs/shading.md's convention: polar
    angle from +y down the rows, azimuth ``atan2(x, -z)`` across the columns) along unit ``d (N,3)``."""
    _, h, w = image.shape
    phi = np.arctan2(d[:, 0], -d[:, 2])  # in (-pi, pi]: column centre j at -pi + 2 pi (j + 1/2) / W
    theta = np.arccos(np.clip(d[:, 1], -1.0, 1.0))
    x = (phi + math.pi) / (2.0 * math.pi) * w - 0.5
    y = np.clip(theta / math.pi * h - 0.5, 0.0, h - 1.0)
    x0 = np.floor(x)
    y0 = np.minimum(np.floor(y), max(h - 2, 0))
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    y1 = np.minimum(y0 + 1, h - 1)
    x1 = (x0 + 1) % w
    x0 = x0 % w
    img = np.moveaxis(image, 0, -1)
    return ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x1]) + fy * ((1 - fx) * img[y1, x0] + fx * img[y1, x1]))


def sh_basis(d: np.ndarray, order: int = 2) -> np.ndarray:
    """``(N,9)`` (``order`` 3: ``(N,16)``): the real SH of bands 0..order at unit ``d (N,3)``
    (docs/shading.md's ordering)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    c1 = math.sqrt(3.0 / (4.0 * math.pi))
    c2 = math.sqrt(15.0 / (4.0 * math.pi))
    c20 = math.sqrt(5.0 / (16.0 * math.pi))
    c22 = math.sqrt(15.0 / (16.0 * math.pi))
    rows = [np.full_like(x, 1.0 / (2.0 * math.sqrt(math.pi))), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z,
            c20 * (3.0 * z * z - 1.0), c2 * x * z, c22 * (x * x - y * y)]
    if order == 3:
        # (2l+1)/(4 pi) (l-m)!/(l+m)! times the associated Legendre polynomials' factors, m = 3, 2, 1, 0
        c33 = math.sqrt(35.0 / (32.0 * math.pi))
        c32 = math.sqrt(105.0 / (4.0 * math.pi))
        c31 = math.sqrt(21.0 / (32.0 * math.pi))
        c30 = math.sqrt(7.0 / (16.0 * math.pi))
        rows += [c33 * y * (3.0 * x * x - y * y), c32 * x * y * z, c31 * y * (5.0 * z * z - 1.0), c30 * z * (5.0 * z * z - 3.0),
                 c31 * x * (5.0 * z * z - 1.0), 0.5 * c32 * z * (x * x - y * y), c33 * x * (x * x - 3.0 * y * y)]
    elif order != 2:
        raise InputError(f"sh_basis: order {order}: expected 2 or 3")
    return np.stack(rows, axis=1)


def _radiance_map(light) -> np.ndarray:
    image = light.radiance if hasattr(light, "radiance") else light
    image = image.detach().double().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image, np.float64)
    if image.ndim != 3 or image.shape[0] != 3:
        raise InputError(f"raytraced_shading: light: expected an EnvironmentLight or a (3, H, W) map, got {image.shape}")
    return image


@torch.no_grad()
def raytraced_shading(geometry, gbuffer, light, *, radius: float = math.inf, bounces: int = 0, spp: int = 256,
                      seed: int = 0, roughness: Optional[float] = None, metalness: float = 0.0,
                      chunk_rays: int = 1 << 20, progress: Optional[bool] = None) -> dict:
    """The lit frame of ``gbuffer``'s camera over the real scene under ``light`` (module docstring);
    ``light`` may be a list of lights, traced with the same rays (one result per light).

    Args:
        geometry: the scene the G-buffer was rendered from (its faces' albedo and roughness).
        gbuffer: a :class:`~torchocc.GBuffer` with ``world_from_view``.
        light: an :class:`~torchocc.shading.EnvironmentLight` (or its ``(3,H,W)`` radiance map).
        radius: ray length; farther means escaped.
        bounces: diffuse interreflections (0: direct lighting from the environment only).
        spp: rays per pixel for each of the diffuse and the specular part.
        roughness: overrides every face's roughness; ``metalness``: every face's (``F0 = 0.04`` for 0).

    Returns:
        ``{"radiance", "diffuse", "specular"}``, ``(B,3,H,W)`` float32 on the G-buffer's device; the
        light along the pixel ray where the primary ray misses (diffuse and specular 0 there).
    """
    from .ggx import alpha as ggx_alpha
    from .ggx import sample_reflection

    if spp < 1:
        raise InputError(f"raytraced_shading: spp = {spp}: expected >= 1")
    if not isinstance(bounces, int) or bounces < 0:
        raise InputError(f"raytraced_shading: bounces = {bounces!r}: expected an integer >= 0")
    if not 0.0 <= metalness <= 1.0:
        raise InputError(f"raytraced_shading: metalness = {metalness!r}: expected a value in [0, 1]")
    several = isinstance(light, (list, tuple))
    envs = [_radiance_map(x) for x in (light if several else [light])]
    tracer, (b, h, w), idx, positions, normals, faces = _surface_points(geometry, gbuffer, radius)
    pose = gbuffer.world_from_view.double().cpu().numpy()
    cams = np.repeat(pose[:, :3, 3], h * w, axis=0)[idx]
    views = cams - positions
    views /= np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-300)
    face_albedo = np.asarray(tracer.geometry.face_albedo, dtype=np.float64)
    albedo = face_albedo[faces]
    rough = np.full(len(idx), float(roughness)) if roughness is not None else \
        np.asarray(tracer.geometry.face_roughness, dtype=np.float64)[faces]
    f0 = 0.04 * (1.0 - metalness) + albedo * metalness
    diffuse = np.zeros((len(envs), b * h * w, 3))
    specular = np.zeros((len(envs), b * h * w, 3))
    tfar = min(radius, _FAR)
    rng = np.random.default_rng(seed + 11)
    per_chunk = max(1, chunk_rays // spp)
    bar = progress_bar(len(idx), progress, "raytraced_shading")
    for start in range(0, len(idx), per_chunk):
        stop = min(start + per_chunk, len(idx))
        m = stop - start
        p = np.repeat(positions[start:stop], spp, axis=0)
        n = np.repeat(normals[start:stop], spp, axis=0)
        origin = _offset(tracer, p, n)
        u1, u2 = sobol_uniforms(m, spp, seed + start, dims=2)
        d = _cosine_world(n, u1.reshape(-1).numpy(), u2.reshape(-1).numpy())
        skies = [lambda dirs, env=env: latlong_radiance(env, dirs) for env in envs]
        incoming = _trace_paths(tracer, origin, d, face_albedo, bounces, tfar, rng, skies).reshape(len(envs), m, spp, 3).mean(axis=2)
        diffuse[:, idx[start:stop]] = albedo[start:stop] * (1.0 - metalness) * incoming
        # the specular lobe, in each pixel's frame about its geometric normal
        nt = torch.from_numpy(normals[start:stop])
        t1, t2 = (x.numpy() for x in orthonormal_basis(nt))
        vw = views[start:stop]
        v_local = np.stack([(vw * t1).sum(1), (vw * t2).sum(1), np.maximum((vw * normals[start:stop]).sum(1), 1e-4)], axis=1)
        v_local /= np.linalg.norm(v_local, axis=1, keepdims=True)
        s1, s2 = sobol_uniforms(m, spp, seed + 7919 + start, dims=2)
        vs = np.broadcast_to(v_local[:, None, :], (m, spp, 3))
        l_local, weight = sample_reflection(vs, ggx_alpha(rough[start:stop])[:, None], s1.numpy(), s2.numpy())
        half = l_local + vs
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-300)
        v_dot_h = np.clip((vs * half).sum(-1), 0.0, 1.0)
        schlick = f0[start:stop, None, :] + (1.0 - f0[start:stop, None, :]) * ((1.0 - v_dot_h) ** 5)[..., None]
        l_world = (l_local[..., 0:1] * t1[:, None] + l_local[..., 1:2] * t2[:, None]
                   + l_local[..., 2:3] * normals[start:stop, None]).reshape(-1, 3)
        blocked = tracer.occluded(origin, l_world, np.full(len(l_world), tfar))
        for i, env in enumerate(envs):
            seen = np.where(blocked[:, None], 0.0, latlong_radiance(env, l_world)).reshape(m, spp, 3)
            specular[i, idx[start:stop]] = (weight[..., None] * schlick * seen).mean(axis=1)
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    # the background: the light along each pixel ray
    from ..camera import pixel_rays

    rays = pixel_rays(gbuffer.intrinsics.double().cpu(), h, w)
    dirs = torch.einsum("bij,bjhw->bhwi", torch.from_numpy(pose[:, :3, :3]), rays).numpy().reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)

    def image(a):
        return torch.from_numpy(a.reshape(b, h, w, 3)).permute(0, 3, 1, 2).float().to(gbuffer.device)

    out = []
    for i, env in enumerate(envs):
        radiance = latlong_radiance(env, dirs)
        radiance[idx] = diffuse[i, idx] + specular[i, idx]
        out.append({"radiance": image(radiance), "diffuse": image(diffuse[i]), "specular": image(specular[i])})
    return out if several else out[0]


@torch.no_grad()
def raytraced_transfer(geometry, gbuffer, *, radius: float = math.inf, spp: int = 256, seed: int = 0,
                       chunk_rays: int = 1 << 21, order: int = 2) -> torch.Tensor:
    """``(B,9,H,W)`` (``order`` 3: ``(B,16,H,W)``) view-space SH transfer ``∫ V(w) max(0, n.w) Y_i(w) dw``
    of the mesh (cosine samples: ``pi`` times the mean of ``V Y_i``); 0 where the primary ray misses."""
    count = (order + 1) ** 2
    if spp < 1:
        raise InputError(f"raytraced_transfer: spp = {spp}: expected >= 1")
    tracer, (b, h, w), idx, positions, normals, _ = _surface_points(geometry, gbuffer, radius)
    view_from_world = np.linalg.inv(gbuffer.world_from_view.double().cpu().numpy())
    batch_of = idx // (h * w)
    out = np.zeros((b * h * w, count))
    tfar = min(radius, _FAR)
    per_chunk = max(1, chunk_rays // spp)
    for start in range(0, len(idx), per_chunk):
        stop = min(start + per_chunk, len(idx))
        m = stop - start
        p = np.repeat(positions[start:stop], spp, axis=0)
        n = np.repeat(normals[start:stop], spp, axis=0)
        u1, u2 = sobol_uniforms(m, spp, seed + start, dims=2)
        d = _cosine_world(n, u1.reshape(-1).numpy(), u2.reshape(-1).numpy())
        free = ~tracer.occluded(_offset(tracer, p, n), d, np.full(len(d), tfar))
        rot = view_from_world[np.repeat(batch_of[start:stop], spp), :3, :3]
        d_view = np.einsum("nij,nj->ni", rot, d)
        y = sh_basis(d_view, order) * free[:, None]
        out[idx[start:stop]] = math.pi * y.reshape(m, spp, count).mean(axis=1)
    return torch.from_numpy(out.reshape(b, h, w, count)).permute(0, 3, 1, 2).float().to(gbuffer.device)
