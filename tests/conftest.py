"""Shared fixtures: rendered scenes cached on disk (EXR) and in memory, keyed by the scene code."""

from __future__ import annotations

import hashlib
import importlib.util
import math
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before anything imports OpenGL

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / ".cache" / "fixtures"

HAS_RENDER = importlib.util.find_spec("pyrender") is not None
HAS_EXR = importlib.util.find_spec("OpenEXR") is not None
HAS_EMBREE = importlib.util.find_spec("embreex") is not None

needs_render = pytest.mark.skipif(not HAS_RENDER, reason="needs the 'render' extra (pyrender on EGL)")
needs_exr = pytest.mark.skipif(not HAS_EXR, reason="needs the 'exr' extra (OpenEXR)")
needs_embree = pytest.mark.skipif(not HAS_EMBREE, reason="needs the 'reference' extra (embreex)")


def _scene_code_hash() -> str:
    h = hashlib.sha256()
    pkg = ROOT / "torchocc"
    for p in [pkg / "scenes.py", pkg / "camera.py", *sorted((pkg / "shaders").glob("*"))]:
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


_MEMO: dict = {}


def render_cached(name: str, width: int, height: int, frame: int = 0):
    """(GBuffer, SceneGeometry) of a scene, from the disk cache when the scene code is unchanged."""
    from torchocc import scenes

    key = (name, width, height, frame)
    if key in _MEMO:
        return _MEMO[key]
    geometry = scenes.geometry(name)
    path = CACHE / _scene_code_hash() / f"{name.replace(':', '_')}_{width}x{height}_f{frame}.exr"
    gbuffer = None
    if HAS_EXR and path.is_file():
        from torchocc import io

        try:
            gbuffer = io.read_gbuffer(path)
        except OSError:
            gbuffer = None
    if gbuffer is None:
        gbuffer, geometry = scenes.render(name, width, height, frame=frame)
        if HAS_EXR:
            from torchocc import io

            io.write_gbuffer(path, gbuffer, half_material=False)
    _MEMO[key] = (gbuffer, geometry)
    return gbuffer, geometry


@pytest.fixture(scope="session")
def scene_cache():
    if not HAS_RENDER:
        pytest.skip("needs the 'render' extra (pyrender on EGL)")
    return render_cached


def analytic_plane(height: int, width: int, yfov_deg: float, tilt_deg: float, roll_deg: float = 0.0,
                   distance: float = 3.0, dtype=torch.float64):
    """Depth and normal of an infinite plane through (0,0,distance), tilted by ``tilt`` about an
    axis in the image plane at angle ``roll``; background where the plane is behind the camera."""
    from torchocc import camera

    k = camera.intrinsics_from_fov(math.radians(yfov_deg), width, height, dtype=dtype)[None]
    t, r = math.radians(tilt_deg), math.radians(roll_deg)
    n = torch.tensor([math.sin(t) * math.sin(r), -math.sin(t) * math.cos(r), -math.cos(t)], dtype=dtype)
    rays = camera.pixel_rays(k, height, width)
    c = n[2] * distance
    denom = torch.einsum("i,bihw->bhw", n, rays)
    z = (c / denom).unsqueeze(1)
    z = torch.where(z > 0, z, torch.zeros_like(z))
    normal = n.view(1, 3, 1, 1).expand(1, 3, height, width).contiguous()
    return z, normal, k
