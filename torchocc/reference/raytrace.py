"""Mesh ground truth with Embree (embreex): ambient occlusion and multi-bounce visibility.

This measures the whole error of a screen-space method, the heightfield assumption included
(docs/ground_truth.md): rays start on the real triangles, from the point a primary ray through each pixel
centre hits, around that triangle's geometric normal (so positions and normals are the
mesh's own, as XeGTAO's reference does), and are traced against the whole scene.

* ``bounces=0``: classic AO, binary visibility within ``radius`` of cosine-weighted rays.
* ``bounces>0``: diffuse path tracing under a constant white dome of radiance 1 with the
  scene's per-face albedo; the result ``V`` is per RGB channel such that the outgoing
  radiance is ``albedo * V`` (single bounce: ``V = AO``). ``bounces=-1`` is unbounded, with
  Russian roulette after three bounces (unbiased); a finite count truncates the series.

Sampling: per-pixel scrambled Sobol points for the first segment (stratified), pseudo-random
numbers after it. Rays are traced in batches of millions (embree is fastest that way).
"""

from __future__ import annotations

import math
import weakref
from typing import Optional

import numpy as np
import torch

from .._checks import InputError
from ..camera import pixel_rays
from .sampling import orthonormal_basis, progress_bar, sobol_uniforms

__all__ = ["EmbreeTracer", "primary_hits", "raytraced_ao", "raytraced_specular_occlusion", "comparison_mask"]

_FAR = 1e30


def _require_embree():
    try:
        from embreex import mesh_construction, rtcore_scene
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "torchocc.reference.raytraced_ao needs embreex: install the 'reference' extra "
            "(pip install 'torchocc[reference]')"
        ) from exc
    return rtcore_scene, mesh_construction


class EmbreeTracer:
    """An Embree scene over a :class:`~torchocc.scenes.SceneGeometry`'s world-space triangles."""

    def __init__(self, geometry):
        rtcore_scene, mesh_construction = _require_embree()
        self.geometry = geometry
        self.scene = rtcore_scene.EmbreeScene()
        triangles = np.ascontiguousarray(geometry.vertices[geometry.faces], dtype=np.float32)
        self._mesh = mesh_construction.TriangleMesh(self.scene, triangles)
        extent = np.ptp(geometry.vertices, axis=0).max()
        self.scale = float(max(extent, 1e-6))

    def intersect(self, origins: np.ndarray, directions: np.ndarray, tfar: Optional[np.ndarray] = None):
        """First hits: ``(t, face, geometric_normal)``; ``face = -1`` for a miss."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        kwargs = {}
        if tfar is not None:
            kwargs["dists"] = np.ascontiguousarray(tfar, dtype=np.float32)
        res = self.scene.run(o, d, query="INTERSECT", output=True, **kwargs)
        return res["tfar"].astype(np.float64), res["primID"].astype(np.int64), res["Ng"].astype(np.float64)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """Boolean: a hit closer than ``tfar``."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        res = self.scene.run(o, d, dists=np.ascontiguousarray(tfar, dtype=np.float32), query="OCCLUDED")
        return res != -1


_TRACERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _tracer(geometry) -> EmbreeTracer:
    if isinstance(geometry, EmbreeTracer):
        return geometry
    try:
        tracer = _TRACERS.get(geometry)
    except TypeError:
        tracer = None
    if tracer is None:
        tracer = EmbreeTracer(geometry)
        try:
            _TRACERS[geometry] = tracer
        except TypeError:
            pass
    return tracer


def _offset(tracer: EmbreeTracer, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    # Self-intersection guard: float32 triangles, so offset by a few ulps of the coordinates.
    eps = 2e-5 * (tracer.scale + np.abs(points).max(axis=1, keepdims=True))
    return points + eps * normals


def primary_hits(geometry, gbuffer) -> dict:
    """Trace a primary ray through every pixel centre of ``gbuffer``'s camera.

    Returns a dict of numpy arrays: ``hit (B,H,W)`` bool, ``position (B,H,W,3)`` world,
    ``normal (B,H,W,3)`` geometric normal facing the camera, ``face (B,H,W)``, ``depth (B,H,W)``
    view-space z of the hit (0 for a miss).
    """
    tracer = _tracer(geometry)
    if gbuffer.world_from_view is None:
        raise InputError("raytraced_ao: the GBuffer needs world_from_view (the camera pose) to trace the mesh")
    b, h, w = gbuffer.batch_size, gbuffer.height, gbuffer.width
    k = gbuffer.intrinsics.double().cpu()
    pose = gbuffer.world_from_view.double().cpu()
    rays = pixel_rays(k, h, w)  # (B,3,H,W), view space, z = 1
    dirs_world = torch.einsum("bij,bjhw->bhwi", pose[:, :3, :3], rays)
    length = dirs_world.norm(dim=-1, keepdim=True)
    dirs_world = (dirs_world / length).numpy().reshape(-1, 3)
    origins = pose[:, None, None, :3, 3].expand(b, h, w, 3).numpy().reshape(-1, 3)
    t, face, ng = tracer.intersect(origins, dirs_world)
    hit = face >= 0
    position = origins + t[:, None] * dirs_world
    ng = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-300)
    ng = np.where((np.sum(ng * dirs_world, axis=1, keepdims=True) > 0), -ng, ng)
    depth = np.where(hit, t / length.numpy().reshape(-1), 0.0)  # ray length -> view z (unit-z rays)
    return {
        "hit": hit.reshape(b, h, w),
        "position": position.reshape(b, h, w, 3),
        "normal": ng.reshape(b, h, w, 3),
        "face": face.reshape(b, h, w),
        "depth": depth.reshape(b, h, w),
    }


def _surface_points(geometry, gbuffer, radius: float):
    """Primary hits of every pixel: ``(tracer, (B,H,W), pixel indices, positions, normals, faces)``."""
    if not radius >= 0:
        raise InputError(f"radius: expected >= 0, got {radius}")
    tracer = _tracer(geometry)
    prim = primary_hits(tracer, gbuffer)
    idx = np.flatnonzero(prim["hit"].reshape(-1))
    return (tracer, prim["hit"].shape, idx, prim["position"].reshape(-1, 3)[idx], prim["normal"].reshape(-1, 3)[idx],
            prim["face"].reshape(-1)[idx])


def _cosine_world(normals: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    n = torch.from_numpy(normals)
    t1, t2 = orthonormal_basis(n)
    r = np.sqrt(u1)
    phi = 2.0 * math.pi * u2
    lz = np.sqrt(np.clip(1.0 - u1, 0.0, None))
    return (r * np.cos(phi))[:, None] * t1.numpy() + (r * np.sin(phi))[:, None] * t2.numpy() + lz[:, None] * normals


@torch.no_grad()
def raytraced_ao(
    geometry,
    gbuffer,
    *,
    radius: float = math.inf,
    spp: int = 256,
    bounces: int = 0,
    seed: int = 0,
    chunk_rays: int = 1 << 21,
    progress: Optional[bool] = None,
    return_bent_normal: bool = False,
):
    """Embree ground truth for the G-buffer's camera over the real scene.

    Args:
        geometry: the :class:`~torchocc.scenes.SceneGeometry` the G-buffer was rendered from
            (or an :class:`EmbreeTracer` over it).
        gbuffer: a :class:`~torchocc.GBuffer` with ``world_from_view``.
        radius: ray length for occlusion (``bounces=0``) and for every path segment otherwise.
        spp: rays (paths) per pixel.
        bounces: 0 for AO; ``k > 0`` for up to ``k`` diffuse bounces; ``-1`` unbounded.
        seed: random seed (deterministic).
        chunk_rays: rays per Embree batch.
        progress: show a tqdm bar (default: when stderr is a terminal).
        return_bent_normal: for ``bounces=0``, also return the view-space bent normal
            (normalised mean of the escaped cosine-distributed directions).

    Returns:
        ``(B,1,H,W)`` visibility for ``bounces=0`` (1 where the primary ray misses), else
        ``(B,3,H,W)`` multi-bounce visibility; float32 on the G-buffer's device.
    """
    if spp < 1:
        raise InputError(f"spp: expected >= 1 paths per pixel, got {spp}")
    if not isinstance(bounces, int) or bounces < -1:
        raise InputError(f"bounces: expected an integer >= 0, or -1 for unbounded, got {bounces!r}")
    tracer, (b, h, w), idx, positions, normals, _ = _surface_points(geometry, gbuffer, radius)
    channels = 1 if bounces == 0 else 3
    out = np.ones((b * h * w, channels), dtype=np.float64)
    bent_acc = np.zeros((len(idx), 3), dtype=np.float64) if return_bent_normal and bounces == 0 else None
    tfar_value = min(radius, _FAR)
    rng = np.random.default_rng(seed + 7)
    pixels_per_chunk = max(1, chunk_rays // spp)
    bar = progress_bar(len(idx), progress, "raytraced_ao" if bounces == 0 else "path tracing")
    face_albedo = np.asarray(tracer.geometry.face_albedo, dtype=np.float64)
    for start in range(0, len(idx), pixels_per_chunk):
        stop = min(start + pixels_per_chunk, len(idx))
        m = stop - start
        u1, u2 = sobol_uniforms(m, spp, seed + start, dims=2)
        p = np.repeat(positions[start:stop], spp, axis=0)
        n = np.repeat(normals[start:stop], spp, axis=0)
        d = _cosine_world(n, u1.reshape(-1).numpy(), u2.reshape(-1).numpy())
        origin = _offset(tracer, p, n)
        if bounces == 0:
            blocked = tracer.occluded(origin, d, np.full(len(d), tfar_value))
            escaped = (~blocked).reshape(m, spp)
            out[idx[start:stop], 0] = escaped.mean(axis=1)
            if bent_acc is not None:
                bent_acc[start:stop] = (escaped[..., None] * d.reshape(m, spp, 3)).sum(axis=1)
        else:
            radiance = _trace_paths(tracer, origin, d, face_albedo, bounces, tfar_value, rng)
            out[idx[start:stop]] = radiance.reshape(m, spp, 3).mean(axis=1)
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    device = gbuffer.device
    vis = torch.from_numpy(out.reshape(b, h, w, channels)).permute(0, 3, 1, 2).float().to(device)
    if bent_acc is None:
        return vis
    view_from_world = torch.linalg.inv(gbuffer.world_from_view.double().cpu()).numpy()
    bent_world = np.zeros((b * h * w, 3))
    bent_world[idx] = bent_acc
    norm = np.linalg.norm(bent_world, axis=1, keepdims=True)
    fallback = np.zeros_like(bent_world)
    fallback[idx] = normals
    bent_world = np.where(norm > 0, bent_world / np.maximum(norm, 1e-300), fallback)
    bent_world = bent_world.reshape(b, h * w, 3)
    bent_view = np.einsum("bij,bnj->bni", view_from_world[:, :3, :3], bent_world).reshape(b, h, w, 3)
    bent = torch.from_numpy(bent_view).permute(0, 3, 1, 2).float().to(device)
    return vis, bent


def _trace_paths(tracer, origin, direction, face_albedo, bounces, tfar_value, rng, skies=None) -> np.ndarray:
    """Radiance arriving along each ray after diffuse interreflections.

    Returns ``(N,3)`` under a white dome: 1 for a ray that escapes, else the product of the albedos
    of the surfaces the path bounces off before escaping (Russian roulette after three bounces
    when unbounded). With ``skies``, a list of functions from escape directions ``(M,3)`` to their
    radiance ``(M,3)``, the same paths under each of them: ``(L,N,3)``.
    """
    count = len(origin)
    result = np.zeros((1 if skies is None else len(skies), count, 3))
    throughput = np.ones((count, 3))
    alive = np.arange(count)
    o, d = origin, direction
    depth = 0
    while len(alive):
        t, face, ng = tracer.intersect(o, d, np.full(len(o), tfar_value))
        escaped = face < 0
        if skies is None:
            result[0, alive[escaped]] += throughput[escaped]
        else:
            for i, sky in enumerate(skies):
                result[i, alive[escaped]] += throughput[escaped] * sky(d[escaped])
        keep = ~escaped
        if bounces != -1 and depth >= bounces:
            break  # truncated: paths still inside contribute nothing more
        alive, o, d, t, face, ng = alive[keep], o[keep], d[keep], t[keep], face[keep], ng[keep]
        throughput = throughput[keep] * face_albedo[face]
        if bounces == -1 and depth >= 3:
            survive = np.clip(throughput.max(axis=1), 0.05, 0.95)
            lucky = rng.random(len(alive)) < survive
            throughput = throughput[lucky] / survive[lucky, None]
            alive, o, d, t, ng = alive[lucky], o[lucky], d[lucky], t[lucky], ng[lucky]
        if not len(alive):
            break
        hit = o + t[:, None] * d
        ng = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-300)
        ng = np.where(np.sum(ng * d, axis=1, keepdims=True) > 0, -ng, ng)  # face the incoming ray
        d = _cosine_world(ng, rng.random(len(alive)), rng.random(len(alive)))
        o = _offset(tracer, hit, ng)
        depth += 1
    return result[0] if skies is None else result


def comparison_mask(geometry, gbuffer, rel_tol: float = 1e-3) -> torch.Tensor:
    """``(B,1,H,W)`` bool: pixels where the G-buffer and the primary ray see the same surface
    (both hit, view depths within ``rel_tol``), the pixels on which estimates are compared."""
    prim = primary_hits(geometry, gbuffer)
    depth = gbuffer.depth[:, 0].detach().double().cpu().numpy()
    same = prim["hit"] & (depth > 0) & (np.abs(prim["depth"] - depth) <= rel_tol * np.maximum(depth, 1e-12))
    return torch.from_numpy(same)[:, None].to(gbuffer.device)


@torch.no_grad()
def raytraced_specular_occlusion(
    geometry,
    gbuffer,
    *,
    spp: int = 256,
    radius: float = math.inf,
    seed: int = 0,
    roughness: Optional[float] = None,
    chunk_rays: int = 1 << 21,
    return_integrals: bool = False,
):
    """Embree ground truth of the specular occlusion ``S = ∫ V f cos / ∫ f cos`` (docs/ground_truth.md).

    Rays leave each pixel's primary-hit point along GGX visible-normal samples for the camera's
    view direction around the triangle's geometric normal (the spherical-cap sampler of
    :mod:`torchocc.reference.ggx`, not the estimators' code), with weight ``w = f cos / pdf``
    (Fresnel 1; G2/G1 in closed form): ``S = Σ V w / Σ w``. Roughness is the hit face's
    (``geometry.face_roughness``) unless ``roughness`` overrides it for every face.

    Returns ``(B,1,H,W)`` (1 where the primary ray misses); with ``return_integrals`` also
    ``(mean(V w), mean(w))`` per pixel, the white-dome integral ``∫ V f cos`` and ``∫ f cos``.
    """
    from .ggx import alpha as ggx_alpha
    from .ggx import sample_reflection

    if spp < 1:
        raise InputError(f"spp: expected >= 1 rays per pixel, got {spp}")
    tracer, (b, h, w), idx, positions, normals, faces = _surface_points(geometry, gbuffer, radius)
    cams = np.repeat(gbuffer.world_from_view.double().cpu().numpy()[:, :3, 3], h * w, axis=0)[idx]
    views = cams - positions
    views /= np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-300)
    rough = np.full(len(idx), float(roughness)) if roughness is not None else \
        np.asarray(tracer.geometry.face_roughness, dtype=np.float64)[faces]
    so = np.ones(b * h * w)
    vw = np.zeros(b * h * w)
    ww = np.zeros(b * h * w)
    tfar_value = min(radius, _FAR)
    pixels_per_chunk = max(1, chunk_rays // spp)
    for start in range(0, len(idx), pixels_per_chunk):
        stop = min(start + pixels_per_chunk, len(idx))
        m = stop - start
        n = torch.from_numpy(normals[start:stop])
        t1, t2 = orthonormal_basis(n)
        v_world = torch.from_numpy(views[start:stop])
        v_local = torch.stack([(v_world * t1).sum(1), (v_world * t2).sum(1), (v_world * n).sum(1)], dim=1)
        v_local[:, 2] = v_local[:, 2].clamp_min(1e-4)
        v_local = v_local / v_local.norm(dim=1, keepdim=True)
        # GGX from torchocc.reference.ggx (written apart from the estimators' torchocc.ggx)
        alpha = ggx_alpha(rough[start:stop])
        u1, u2 = sobol_uniforms(m, spp, seed + start, dims=2)
        vs = np.broadcast_to(v_local.numpy()[:, None, :], (m, spp, 3))
        l_local, weight = sample_reflection(vs, alpha[:, None], u1.numpy(), u2.numpy())
        l_local = torch.from_numpy(l_local)
        l_world = l_local[..., 0:1] * t1[:, None] + l_local[..., 1:2] * t2[:, None] + l_local[..., 2:3] * n[:, None]
        d = l_world.reshape(-1, 3).numpy()
        p = np.repeat(positions[start:stop], spp, axis=0)
        nn_ = np.repeat(normals[start:stop], spp, axis=0)
        blocked = tracer.occluded(_offset(tracer, p, nn_), d, np.full(len(d), tfar_value)).reshape(m, spp)
        wt = weight
        visible = (~blocked) & (wt > 0)
        sum_w = wt.sum(axis=1)
        sum_vw = (wt * visible).sum(axis=1)
        so[idx[start:stop]] = np.where(sum_w > 0, sum_vw / np.maximum(sum_w, 1e-300), 1.0)
        vw[idx[start:stop]] = sum_vw / spp
        ww[idx[start:stop]] = sum_w / spp
    device = gbuffer.device

    def t(a):
        return torch.from_numpy(a.reshape(b, 1, h, w)).float().to(device)

    return (t(so), t(vw), t(ww)) if return_integrals else t(so)
