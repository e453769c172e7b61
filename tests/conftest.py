"""Shared fixtures: rendered scenes cached on disk (EXR) and in memory, keyed by the scene code."""

from __future__ import annotations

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

# A test that needs an optional extra carries its marker (declared in pyproject.toml); it is skipped
# where the extra is missing, and `-m "not render"` etc. deselects them. Tests that take the
# `scene_cache` fixture are marked `render` automatically.
needs_render = pytest.mark.render
needs_exr = pytest.mark.exr
needs_embree = pytest.mark.embree
_EXTRAS = {"render": (HAS_RENDER, "the 'render' extra (pyrender on EGL)"), "exr": (HAS_EXR, "the 'exr' extra (OpenEXR)"),
           "embree": (HAS_EMBREE, "the 'reference' extra (embreex)")}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "scene_cache" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.render)


def pytest_runtest_setup(item):
    for name, (present, what) in _EXTRAS.items():
        if not present and item.get_closest_marker(name) is not None:
            pytest.skip(f"needs {what}")


def _scene_code_hash() -> str:
    from torchocc.evaluation import scene_code_hash

    return scene_code_hash()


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
        from torchocc import read_gbuffer

        try:
            gbuffer = read_gbuffer(path)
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


def analytic_slab(height: int = 96, width: int = 128, fov_deg: float = 70.0, slab_height: float = 0.5, half: float = 0.5,
                  thickness: float = 0.02, eye=(0.0, 1.4, -1.6), target=(0.0, 0.0, 0.0)):
    """A floor (y = 0, world y up) under a thin square slab ``[-half, half] x [slab_height,
    slab_height + thickness] x [-half, half]``, ray cast exactly (float64) from a camera at ``eye``.

    Returns ``(depth, normal, K, back_depth, floor_points)``: view z and view-space (OpenCV frame)
    normals of the first surface, the view z where each ray leaves the slab (0 off it), and the
    world position of every floor pixel ``(1,3,H,W)`` (NaN elsewhere).
    """
    from torchocc import camera

    dt = torch.float64
    k = camera.intrinsics_from_fov(math.radians(fov_deg), width, height, dtype=dt)[None]
    eye_t, target_t = torch.tensor(eye, dtype=dt), torch.tensor(target, dtype=dt)
    forward = (target_t - eye_t) / (target_t - eye_t).norm()
    right = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=dt), forward)
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    view_from_world = torch.stack([right, down, forward])  # rows: the view axes (x right, y down, z forward)
    rays = torch.einsum("ij,ihw->jhw", view_from_world, camera.pixel_rays(k, height, width)[0])  # world, unit view z
    origin = eye_t.view(3, 1, 1)
    inf = torch.full((height, width), math.inf, dtype=dt)
    t_floor = torch.where(rays[1] < 0, -origin[1] / rays[1], inf)
    lo = torch.tensor([-half, slab_height, -half], dtype=dt).view(3, 1, 1)
    hi = torch.tensor([half, slab_height + thickness, half], dtype=dt).view(3, 1, 1)
    step = torch.where(rays.abs() > 1e-15, rays, torch.full_like(rays, 1e-15))
    t1, t2 = (lo - origin) / step, (hi - origin) / step
    t_near, t_far = torch.minimum(t1, t2), torch.maximum(t1, t2)
    t_in, t_out = t_near.amax(0), t_far.amin(0)
    on_slab = (t_out >= t_in) & (t_out > 0) & (t_in < t_floor)
    entry_axis = t_near.argmax(0)
    n_slab = torch.stack([torch.where(entry_axis == a, -torch.sign(rays[a]), torch.zeros_like(rays[a])) for a in range(3)])
    n_world = torch.where(on_slab.unsqueeze(0), n_slab, torch.tensor([0.0, 1.0, 0.0], dtype=dt).view(3, 1, 1))
    t = torch.where(on_slab, t_in, t_floor)
    valid = torch.isfinite(t)
    depth = torch.where(valid, t, torch.zeros_like(t))  # the rays have unit view z
    back = torch.where(on_slab, t_out, torch.zeros_like(t))
    point = origin + rays * t.unsqueeze(0)
    floor = torch.where((valid & ~on_slab).unsqueeze(0), point, torch.full_like(point, math.nan))
    normal = torch.einsum("ij,jhw->ihw", view_from_world, n_world)
    return depth[None, None], normal[None], k, back[None, None], floor[None]


def slab_blocked_fraction(px, pz, height, x0, x1, z0, z1):
    """Cosine-weighted fraction of a floor point's hemisphere blocked by the parallel rectangle
    ``[x0, x1] x [z0, z1]`` at ``height`` above it (unbounded radius): the point-to-rectangle form
    factor, summed over the rectangle's four corners (Howell, A Catalog of Radiation Heat Transfer
    Configuration Factors, B-3: a differential area below the corner of a parallel rectangle)."""
    def corner(a, b):
        x, y = a / height, b / height
        sx, sy = torch.sqrt(1 + x * x), torch.sqrt(1 + y * y)
        return (x / sx * torch.atan(y / sx) + y / sy * torch.atan(x / sy)) / (2 * math.pi)

    return corner(x1 - px, z1 - pz) - corner(x0 - px, z1 - pz) - corner(x1 - px, z0 - pz) + corner(x0 - px, z0 - pz)
