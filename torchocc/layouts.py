"""G-buffers in other renderers' conventions, read into a :class:`~torchocc.GBuffer` and checked.

Every layout is a small adapter that finds a frame's passes and says what they hold (a
:class:`_Raw`); one converter turns that into view z, OpenCV-frame view normals and ``K``
(docs/conventions.md), and the consistency checks measure whether the result is what the files
meant. The layouts, their file names and defaults are in docs/gbuffers.md:

==========  ===============================================================================
layout      files
==========  ===============================================================================
torchocc    one EXR: ``Z``, ``N.x/y/z``, header ``torchocc.intrinsics`` (:mod:`torchocc.io`)
vray        one EXR per pass: ``<name>_Position.exr`` / ``<name>_VRaySamplerInfo.exr``
            (camera-space points, OpenGL frame), ``<name>_normal.exr`` (``n*0.5+0.5``, OpenGL
            frame), header ``cameraFov`` (horizontal, degrees)
blender     a multilayer EXR (``<ViewLayer>.Depth.Z``, ``<ViewLayer>.Normal.X/Y/Z`` in world
            space, optional ``DiffCol``) + a camera JSON (scripts/blender_export_camera.py)
opengl      one EXR: ``Z`` (distance along -z) or an NDC depth buffer, normals in the OpenGL
            camera frame, ``K`` from ``fov`` / ``intrinsics``
nerf        ``transforms.json`` (``fl_x``/``fl_y``/``cx``/``cy`` or ``camera_angle_x``; per-frame
            ``transform_matrix``, OpenGL camera-to-world) + depth images (EXR or 16-bit PNG)
==========  ===============================================================================

A check that fails raises :class:`LayoutError` with the file, the measured figure and, where
another convention would pass, the setting that fixes it.
"""

from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from ._checks import FRAME_LIMITS, InputError, checks_off_hint, frame_figures, frame_problems
from .camera import normals_from_depth, pixel_rays, scale_intrinsics
from .gbuffer import GBuffer
from .options import INPUT_OPTIONS, LAYOUTS

__all__ = ["Layout", "LayoutError", "read_frame", "check_gbuffer", "guess_layout", "describe", "frame_files", "frame_sources",
           "CHECK_LIMITS"]

# The checks' limits (docs/gbuffers.md, "What is checked"), with the facing and unit-length limits
# of every frame (torchocc._checks.FRAME_LIMITS). Measured by scripts/check_calibration.py on every
# procedural scene in every layout, written as production renderers write their passes
# (supersampled 2x2, 4x4 and 8x8 with box and Gaussian filters, one jittered sample per pixel,
# bump-mapped normals of 8 degrees, half storage; 1680 frames at 64x48): facing >= 96.2%, unit
# deviation <= 0.0047, the median angle of the 7x7-averaged normals to the depth's <= 4.6 degrees
# (0.0001 on plain renders), the position pass's fitted camera within 0.16% in focal length and
# 0.017 px in principal point of the true one, its median residual through that camera <= 0.43 px
# (one jittered sample; the residual through K, 0.44 px, is noise and not judged). The wrong
# conventions on the same frames at their nearest to passing: facing 3.2%, unit deviation 0.18, a
# normal angle of 12.4 degrees (ray distance read as z), a 2.7% focal error (a 2% wider field of
# view), a 0.50 px principal point offset.
CHECK_LIMITS = {
    "facing_fraction": FRAME_LIMITS["facing_fraction"],  # of the valid pixels with n . V > 0 (at least)
    "unit_deviation": FRAME_LIMITS["unit_deviation"],  # median | |n| - 1 | (at most)
    "normal_angle_deg": 7.5,  # median angle between the 7x7-averaged normals and normals of the depth (1.6x both ways)
    "focal_error": 0.005,  # relative, between K and the pinhole camera the position pass implies
    "principal_offset_px": 0.25,  # between K's principal point and the one the position pass implies
    "fit_residual_px": 2.0,  # median distance of a position-pass point from its pixel through that camera
}


class LayoutError(InputError):
    """A G-buffer that its layout cannot read, or that fails a consistency check."""


@dataclass(frozen=True)
class Layout:
    """How to read a frame's files: the layout and any conventions that override its defaults
    (``None``: the layout's). Every field is declared in ``torchocc.options.INPUT_OPTIONS``."""

    layout: str = "torchocc"
    depth_kind: Optional[str] = None
    normal_frame: Optional[str] = None
    normal_encoding: Optional[str] = None
    position_frame: Optional[str] = None
    intrinsics: Optional[tuple] = None
    fov: Optional[float] = None
    fov_axis: str = "x"
    near: Optional[float] = None
    far: Optional[float] = None
    depth_scale: Optional[float] = None
    max_depth: float = 1e9
    camera: Optional[str] = None
    view_layer: Optional[str] = None
    checks: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            INPUT_OPTIONS[f.name].check(getattr(self, f.name), f.name, "Layout: ")
        if self.intrinsics is not None:
            object.__setattr__(self, "intrinsics", tuple(tuple(float(x) for x in row) for row in self.intrinsics))

    @classmethod
    def of(cls, layout) -> "Layout":
        """A :class:`Layout` from a layout name, a mapping of options or a layout."""
        if isinstance(layout, Layout):
            return layout
        if isinstance(layout, str):
            return cls(layout=layout)
        if isinstance(layout, dict):
            unknown = [k for k in layout if k not in INPUT_OPTIONS]
            if unknown:
                raise InputError(f"Layout: unknown option(s) {unknown}; expected {', '.join(INPUT_OPTIONS)}")
            return cls(**layout)
        raise InputError(f"layout = {layout!r}: expected one of {LAYOUTS}, a mapping of input options or a Layout")

    def options(self) -> dict:
        """The fields that differ from their defaults."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}


@dataclass
class _Raw:
    """What a frame's files hold, before any conversion (arrays are float64 numpy)."""

    source: str  # the file (and frame) named by every message
    depth: np.ndarray  # (H,W), or (3,H,W) for a position pass
    depth_kind: str
    normal: Optional[np.ndarray]  # (3,H,W) or None
    normal_frame: str
    normal_encoding: str
    position_frame: str = "view_opengl"
    k: Optional[np.ndarray] = None  # 3x3, torchocc's pixel convention
    k_source: str = ""
    world_from_view: Optional[np.ndarray] = None  # 4x4 OpenCV camera-to-world
    albedo: Optional[np.ndarray] = None
    roughness: Optional[np.ndarray] = None
    back_depth: Optional[np.ndarray] = None
    half_depth: bool = False  # the depth was stored as half floats (65504 = background)
    near: Optional[float] = None
    far: Optional[float] = None

    @property
    def size(self) -> tuple:
        return self.depth.shape[-2:]


# ------------------------------------------------------------------------------- conversion
_GL = np.diag([1.0, -1.0, -1.0])  # OpenGL camera frame <-> OpenCV (y and z negated)


def _position_cv(raw: _Raw, frame: str) -> np.ndarray:
    """The position pass ``(3,H,W)`` in the OpenCV view frame (``frame``: the pass's own)."""
    return np.einsum("ij,jhw->ihw", _GL, raw.depth) if frame == "view_opengl" else raw.depth


def k_from_fov(fov_deg: float, axis: str, width: int, height: int) -> np.ndarray:
    """Square-pixel intrinsics with a centred principal point and a field of view along ``axis``."""
    half = (width if axis == "x" else height) / 2.0
    f = half / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def fov_of(k: np.ndarray, axis: str, width: int, height: int) -> float:
    """The field of view (degrees) of ``K`` along ``axis``."""
    f, half = (k[0, 0], width / 2.0) if axis == "x" else (k[1, 1], height / 2.0)
    return math.degrees(2.0 * math.atan(half / f)) if f > 0 else math.nan


def _intrinsics(raw: _Raw, layout: Layout) -> np.ndarray:
    h, w = raw.size
    if layout.intrinsics is not None:
        return np.asarray(layout.intrinsics, dtype=np.float64)
    if layout.fov is not None:
        return k_from_fov(layout.fov, layout.fov_axis, w, h)
    if raw.k is None:
        raise LayoutError(f"{raw.source}: no camera intrinsics in the files ({raw.k_source or 'nothing found'}); "
                          "give `fov` (degrees, with `fov_axis`) or `intrinsics` in the input options")
    return raw.k


def _view_z(raw: _Raw, layout: Layout, k: np.ndarray) -> np.ndarray:
    """View z of every pixel as the files give it, before background is set aside (NaN and
    negative values kept: the checks count them)."""
    kind = layout.depth_kind or raw.depth_kind
    h, w = raw.size
    with np.errstate(invalid="ignore", divide="ignore"):
        if kind == "position":
            if raw.depth.ndim != 3:
                raise LayoutError(f"{raw.source}: depth_kind 'position' needs a 3-channel position pass")
            z = _position_cv(raw, layout.position_frame or raw.position_frame)[2].copy()
        else:
            d = raw.depth if raw.depth.ndim == 2 else raw.depth[0]
            if kind == "z":
                z = d.copy()
            elif kind == "ray_distance":
                rays = pixel_rays(torch.from_numpy(k)[None], h, w)[0].numpy()  # (3,H,W), unit z
                z = d / np.sqrt((rays * rays).sum(0))
            else:  # ndc: an OpenGL depth buffer in [0,1]
                near = layout.near if layout.near is not None else raw.near
                far = layout.far if layout.far is not None else raw.far
                if near is None or far is None:
                    raise LayoutError(f"{raw.source}: an NDC depth buffer needs `near` and `far` in the input options")
                ndc = 2.0 * d - 1.0
                z = 2.0 * near * far / ((far + near) - ndc * (far - near))
                z = np.where(d >= 1.0, 0.0, z)
    return z


def convert(raw: _Raw, layout: Layout, dtype=torch.float32, device=None, **overrides) -> GBuffer:
    """The GBuffer that ``raw`` holds under ``layout`` (``overrides`` replace layout fields: the
    checks use them to try other conventions)."""
    if overrides:
        layout = replace(layout, **overrides)
    k = _intrinsics(raw, layout)
    h, w = raw.size
    with np.errstate(invalid="ignore", divide="ignore"):
        z = _view_z(raw, layout, k)
        background = ~np.isfinite(z) | (z <= 0) | (z >= layout.max_depth)
        if raw.half_depth:
            background |= np.abs(z) >= 65504.0
        z = np.where(background, 0.0, z)
    normal = None if raw.normal is None else raw.normal.astype(np.float64)
    if raw.normal is not None:
        if (layout.normal_encoding or raw.normal_encoding) == "unit":
            normal = normal * 2.0 - 1.0
        frame = layout.normal_frame or raw.normal_frame
        if frame == "view_opengl":
            normal = np.einsum("ij,jhw->ihw", _GL, normal)
        elif frame == "world":
            if raw.world_from_view is None:
                raise LayoutError(f"{raw.source}: world-space normals need the camera pose, and the files give none")
            rotation = raw.world_from_view[:3, :3]
            normal = np.einsum("ji,jhw->ihw", rotation, normal)  # R^T n: world -> view
        normal = np.where(background[None], 0.0, normal)  # non-finite normals on a surface stay (the checks count them)

    def t(a):
        return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(dtype=dtype, device=device)[None]

    back = None if raw.back_depth is None else np.where(np.isfinite(raw.back_depth) & (raw.back_depth > 0),
                                                         raw.back_depth, 0.0)
    if normal is None:  # no normal pass: the normals of the depth
        normal_t = normals_from_depth(t(z[None]).double(), torch.from_numpy(k)[None]).to(dtype=dtype, device=device)
    else:
        normal_t = t(normal)
    try:
        return GBuffer(depth=t(z[None]), normal=normal_t, intrinsics=t(k), albedo=t(raw.albedo),
                       roughness=t(raw.roughness), world_from_view=t(raw.world_from_view), back_depth=t(back))
    except ValueError as exc:
        raise LayoutError(f"{raw.source}: {exc}") from exc


# ------------------------------------------------------------------------------------ checks
def _unit(n: torch.Tensor) -> torch.Tensor:
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _smooth_interior(z: torch.Tensor, tolerance: float = 0.02) -> torch.Tensor:
    """Pixels inside a smooth surface: 1/z (linear across the screen on a plane) has a second
    difference below ``tolerance`` of its value along both image axes, all neighbours on a surface."""
    ok = z > 0
    w = torch.where(ok, 1.0 / torch.where(ok, z, torch.ones_like(z)), torch.zeros_like(z))
    inner = torch.zeros_like(ok)
    c = w[..., 1:-1, 1:-1]
    same = ok[..., 1:-1, 1:-1].clone()
    for (ay, ax), (by, bx) in (((0, 1), (2, 1)), ((1, 0), (1, 2))):
        a = w[..., ay:ay + z.shape[-2] - 2, ax:ax + z.shape[-1] - 2]
        b = w[..., by:by + z.shape[-2] - 2, bx:bx + z.shape[-1] - 2]
        same &= (a > 0) & (b > 0) & ((a + b - 2 * c).abs() <= tolerance * c)
    inner[..., 1:-1, 1:-1] = same
    return inner


def _angle_deg(g: GBuffer) -> Optional[float]:
    """Median angle between the given normals and the normals of the depth, over smooth interior
    pixels; None where fewer than 16 such pixels have a normal (nothing to judge)."""
    z = g.depth.double()
    # 10% of 1/z's second difference: a jittered sample per pixel moves it by a few percent on a plane
    mask = _smooth_interior(z, tolerance=0.1)
    n = g.normal.double()
    n = torch.where(torch.isfinite(n), n, torch.zeros_like(n))
    has = (n * n).sum(1, keepdim=True) > 1e-12
    mask &= has
    if int(mask.sum()) < 16:
        return None
    rebuilt = normals_from_depth(z, g.intrinsics.double())
    # both averaged over 7x7 pixels of the smooth interior first: bump-mapped shading normals tilt
    # about the surface's normal by zero-mean amounts that the window cancels, a wrong convention
    # tilts every pixel the same way (docs/gbuffers.md)
    m = mask.double()
    count = torch.nn.functional.avg_pool2d(m, 7, stride=1, padding=3, count_include_pad=False)
    ok = mask & (count >= 0.3)

    def window(v):
        return torch.nn.functional.avg_pool2d(_unit(v) * m, 7, stride=1, padding=3, count_include_pad=False)

    if int(ok.sum()) < 16:
        return None
    cos = (_unit(window(rebuilt)) * _unit(window(n))).sum(1, keepdim=True).abs().clamp(max=1.0)
    return float(torch.rad2deg(torch.acos(cos[ok])).median())


def _normal_figures(g: GBuffer) -> dict:
    """The normals' figures of the frame checks (torchocc._checks.frame_figures), absent ones left out."""
    figures = frame_figures(g.depth, g.normal, g.intrinsics)
    return {k: figures[k] for k in ("facing_fraction", "unit_deviation") if k in figures}


def _fit_axis(coord: torch.Tensor, ratio: torch.Tensor) -> tuple[float, float, torch.Tensor]:
    """Least squares of ``coord = f * ratio + c`` (a pinhole camera along one axis), refit once
    without the points more than 4 median residuals off (silhouettes, where a filtered position
    pass mixes two surfaces): ``(f, c, residuals of every point)``."""
    keep = torch.ones_like(coord, dtype=torch.bool)
    for _ in range(2):
        x, y = ratio[keep], coord[keep]
        a = torch.stack([x, torch.ones_like(x)], dim=1)
        solution = torch.linalg.lstsq(a, y[:, None]).solution[:, 0]
        f, c = float(solution[0]), float(solution[1])
        residual = coord - (f * ratio + c)
        keep = residual.abs() <= 4.0 * residual.abs().median().clamp_min(1e-6)
    return f, c, residual


def _position_figures(raw: _Raw, g: GBuffer, frame: str) -> dict:
    """How the position pass projects through ``K``: the pinhole camera it implies (least squares
    over the surface pixels) against ``K`` (relative focal error, principal point offset), the
    median residual through that camera, and through ``K`` itself."""
    z = g.depth[0, 0].double()
    p = torch.from_numpy(_position_cv(raw, frame))
    valid = (z > 0) & torch.isfinite(p).all(0) & (p[2] > 0)
    if int(valid.sum()) < 16:
        return {}
    k = g.intrinsics[0].double()
    h, w = z.shape
    jj = torch.arange(w, dtype=torch.float64).view(1, w).expand(h, w)[valid]
    ii = torch.arange(h, dtype=torch.float64).view(h, 1).expand(h, w)[valid]
    x, y = (p[0] / p[2])[valid], (p[1] / p[2])[valid]
    fx, cx, rx = _fit_axis(jj, x)
    fy, cy, ry = _fit_axis(ii, y)
    through_k = torch.sqrt((k[0, 0] * x + k[0, 2] - jj) ** 2 + (k[1, 1] * y + k[1, 2] - ii) ** 2)
    return {"reprojection_px": float(through_k.median()),
            "fit_residual_px": float(torch.sqrt(rx ** 2 + ry ** 2).median()),
            "focal_error": max(abs(fx / float(k[0, 0]) - 1.0), abs(fy / float(k[1, 1]) - 1.0)),
            "principal_offset_px": max(abs(cx - float(k[0, 2])), abs(cy - float(k[1, 2]))),
            "_fit": (fx, fy, cx, cy)}


def _fov_search(raw: _Raw, layout: Layout, assemble: Callable) -> tuple[float, float]:
    """The focal-length scale (and its median angle) under which the depth best agrees with the normals."""
    k = _intrinsics(raw, layout)
    h, w = raw.size
    factor = max(1, int(math.ceil(max(h, w) / 256)))  # the search runs on a subsampled depth

    def angle_at(scale: float) -> float:
        ks = k.copy()
        ks[0, 0] *= scale
        ks[1, 1] *= scale
        g = assemble(intrinsics=tuple(map(tuple, ks)))
        if factor > 1:
            g = GBuffer(depth=g.depth[..., ::factor, ::factor], normal=g.normal[..., ::factor, ::factor],
                        intrinsics=scale_intrinsics(g.intrinsics, factor))
        value = _angle_deg(g)
        return math.inf if value is None else value

    grid = np.geomspace(0.35, 3.0, 49)  # 4.6% apart
    values = [angle_at(float(s)) for s in grid]
    i = int(np.argmin(values))
    lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, len(grid) - 1)])
    ratio = (math.sqrt(5.0) - 1.0) / 2.0  # golden-section refinement between the neighbours
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = angle_at(math.exp(a)), angle_at(math.exp(b))
    for _ in range(16):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = angle_at(math.exp(a))
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = angle_at(math.exp(b))
    scale = math.exp((lo + hi) / 2.0)
    return scale, angle_at(scale)


def _judged(figures: dict) -> dict:
    return {k: v for k, v in figures.items() if not k.startswith("_")}


def _fails(key: str, value: Optional[float]) -> bool:
    """Whether a figure fails its limit (an absent figure has nothing to judge; NaN always fails)."""
    if value is None:
        return False
    if math.isnan(value):
        return True
    return value < CHECK_LIMITS[key] if key == "facing_fraction" else value > CHECK_LIMITS[key]


def _position_fix(raw: _Raw, layout: Layout, g: GBuffer, fit, frame: str) -> Optional[str]:
    """The camera setting the position pass implies, as input options, if it passes the check
    under that setting and differs from the one in effect."""
    fx, fy, cx, cy = fit
    h, w = raw.size
    k = g.intrinsics[0].double().numpy()
    if abs(fx / k[0, 0] - 1.0) > CHECK_LIMITS["focal_error"] and \
            max(abs(cx - k[0, 2]), abs(cy - k[1, 2])) <= CHECK_LIMITS["principal_offset_px"] and \
            abs(fy / fx - k[1, 1] / k[0, 0]) <= 1e-3 * k[1, 1] / k[0, 0]:
        fov = fov_of(np.array([[fx, 0, k[0, 2]], [0, fy, k[1, 2]], [0, 0, 1]]), "x", w, h)
        option = {"fov": round(fov, 3), "fov_axis": "x"}
        text = f"`fov: {fov:.3f}` (horizontal)"
    else:
        m = ((round(fx, 4), 0.0, round(cx, 4)), (0.0, round(fy, 4), round(cy, 4)), (0.0, 0.0, 1.0))
        option = {"intrinsics": m, "fov": None}
        text = f"`intrinsics: {[list(r) for r in m]}`"
    try:
        g2 = convert(raw, layout, dtype=torch.float64, **option)
    except LayoutError:
        return None
    after = _position_figures(raw, g2, frame)
    if any(_fails(key, after.get(key)) for key in ("focal_error", "principal_offset_px")):
        return None
    return text


def check_gbuffer(raw: _Raw, layout: Layout, g: Optional[GBuffer] = None) -> dict:
    """Measure the consistency figures of a frame (see :data:`CHECK_LIMITS`); raise
    :class:`LayoutError` naming the file, the figure and the likely fix where one fails. The frame
    checks every input gets (torchocc._checks.frame_problems: intrinsics, NaN / negative depth,
    holes, empty or non-finite normals) come first, on the depth as the files give it."""
    k_source = "the input options" if layout.intrinsics is not None or layout.fov is not None else raw.k_source

    def assemble(**o):
        return convert(raw, layout, dtype=torch.float64, **o)

    g = assemble() if g is None else g
    kind = layout.depth_kind or raw.depth_kind
    with np.errstate(invalid="ignore"):
        z_files = torch.from_numpy(_view_z(raw, layout, g.intrinsics[0].double().numpy()))[None, None]
    # the frame checks on the depth as stored (background: 0, +inf, or beyond max_depth / 65504)
    finite = torch.isfinite(z_files)  # +inf stays: an isolated one is a hole, not background
    stored_background = finite & ((z_files >= layout.max_depth) | ((z_files.abs() >= 65504.0) if raw.half_depth else False))
    z_files = torch.where(stored_background, torch.zeros_like(z_files), z_files)
    problems = frame_problems(z_files, g.normal if raw.normal is not None else None, g.intrinsics, orientation=False)
    if problems:
        raise LayoutError(f"{raw.source}: " + "; ".join(problems)
                          + f" ({checks_off_hint(python='read_gbuffer(..., checks=False) reads it as it is')})")
    figures = {}
    if kind == "position":
        figures.update(_position_figures(raw, g, layout.position_frame or raw.position_frame))
    if raw.normal is not None:
        figures.update(_normal_figures(g))
        angle = _angle_deg(g)
        if angle is not None:
            figures["normal_angle_deg"] = angle

    def passes(gb, keys=("facing_fraction", "unit_deviation", "normal_angle_deg")) -> bool:
        got = {**_normal_figures(gb), "normal_angle_deg": _angle_deg(gb)}
        return not any(_fails(key, got.get(key)) for key in keys)

    def alternatives(candidates):
        """The first override (as 'key: value' text) under which every normal check passes."""
        for override in candidates:
            try:
                if passes(assemble(**override)):
                    return ", ".join(f"`{k}: {v}`" for k, v in override.items())
            except LayoutError:
                continue
        return None

    frame = layout.normal_frame or raw.normal_frame
    encoding = layout.normal_encoding or raw.normal_encoding
    frames = [f for f in ("view_opencv", "view_opengl", "world") if f != frame]
    encodings = [e for e in ("signed", "unit") if e != encoding]
    normal_fixes = [{"normal_frame": f} for f in frames] + [{"normal_encoding": e} for e in encodings] + [
        {"normal_frame": f, "normal_encoding": e} for f in frames for e in encodings]

    position_frame = layout.position_frame or raw.position_frame
    if _fails("fit_residual_px", figures.get("fit_residual_px")):
        other = "view_opencv" if position_frame == "view_opengl" else "view_opengl"
        problems.append(f"the position pass is not a pinhole camera's view: through the best-fitting one its points "
                        f"lie a median {figures['fit_residual_px']:.2f} px from their pixels (limit "
                        f"{CHECK_LIMITS['fit_residual_px']} px; read as `position_frame: {position_frame}`): "
                        f"world-space positions? (camera-space points are expected; or `position_frame: {other}`)")
    elif _fails("focal_error", figures.get("focal_error")) or _fails("principal_offset_px", figures.get("principal_offset_px")):
        h, w = raw.size
        fx, fy, cx, cy = figures["_fit"]
        k = g.intrinsics[0].double().numpy()
        fix = _position_fix(raw, layout, g, figures["_fit"], position_frame)
        problems.append(f"the position pass implies another camera than the intrinsics: focal length {fx:.3f} px "
                        f"(horizontal field of view {fov_of(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), 'x', w, h):.3f} "
                        f"deg) and principal point ({cx:.3f}, {cy:.3f}); the camera gives {k[0, 0]:.3f} px "
                        f"({fov_of(k, 'x', w, h):.3f} deg) and ({k[0, 2]:.3f}, {k[1, 2]:.3f}) from {k_source} "
                        f"(limits: {100 * CHECK_LIMITS['focal_error']:.1f}% focal, {CHECK_LIMITS['principal_offset_px']} px)"
                        + (f"; set {fix}" if fix else ""))
    f = figures.get("facing_fraction")
    u = figures.get("unit_deviation")
    a = figures.get("normal_angle_deg")
    if _fails("unit_deviation", u):
        fix = alternatives([{"normal_encoding": e} for e in encodings] + normal_fixes)
        problems.append(f"the decoded normals are not unit length (median | |n| - 1 | = {u:.3f}, limit "
                        f"{CHECK_LIMITS['unit_deviation']}; read as `normal_encoding: {encoding}`)"
                        + (f"; they are with {fix}" if fix else ""))
    elif _fails("facing_fraction", f):
        fix = alternatives(normal_fixes)
        hint = (f"; they do with {fix}" if fix else
                "; no other normal frame or encoding fixes it (are these normals, and is the pose right?)")
        problems.append(f"only {100 * f:.1f}% of the normals face the camera (read as `normal_frame: {frame}`; "
                        f"expected at least {100 * CHECK_LIMITS['facing_fraction']:.0f}%)" + hint)
    elif _fails("normal_angle_deg", a):
        fixes = []
        for other in [d for d in ("z", "ray_distance") if d != kind and kind in ("z", "ray_distance")]:
            if passes(assemble(depth_kind=other), ("normal_angle_deg",)):
                fixes.append(f"`depth_kind: {other}` (the depth looks like {'distance along the ray' if other == 'ray_distance' else 'view z'})")
        if not fixes:
            frame_fix = alternatives([{"normal_frame": fr} for fr in frames])
            if frame_fix:
                fixes.append(frame_fix)
        if not fixes:
            scale, angle = _fov_search(raw, layout, assemble)
            if angle <= CHECK_LIMITS["normal_angle_deg"] and abs(scale - 1.0) > 0.01:
                h, w = raw.size
                k = _intrinsics(raw, layout).copy()
                k[0, 0] *= scale
                given = fov_of(_intrinsics(raw, layout), "x", w, h)
                fixes.append(f"`fov: {fov_of(k, 'x', w, h):.1f}` (the depth and normals agree, median {angle:.2f} deg, "
                             f"at a horizontal field of view of {fov_of(k, 'x', w, h):.1f} deg; the camera gives "
                             f"{given:.1f} deg from {k_source})")
        problems.append(f"the depth and the normals disagree: median angle {a:.1f} deg between the normals and the normals "
                        f"of the depth (limit {CHECK_LIMITS['normal_angle_deg']} deg; depth read as `depth_kind: {kind}`)"
                        + (f"; they agree with {fixes[0]}" if fixes else
                           "; neither the depth kind, the normal frame nor the field of view explains it"))
    if problems:
        raise LayoutError(f"{raw.source}: " + "; ".join(problems)
                          + f" ({checks_off_hint(python='read_gbuffer(..., checks=False) reads it as it is')})")
    return _judged(figures)


# ------------------------------------------------------------------------------------- files
def _exr(path: Path):
    from .io import read_exr

    return read_exr(path)


def _half(channels: dict, name: str) -> bool:
    return channels[name].dtype == np.float16


def _pick(channels: dict, candidates, path: Path, what: str, required: bool = True):
    """The first candidate tuple of channel names that the file holds entirely."""
    for names in candidates:
        if all(n in channels for n in names):
            return names
    if required:
        raise LayoutError(f"{path}: no {what} channels (looked for {', '.join('/'.join(c) for c in candidates)}; "
                          f"the file has {', '.join(sorted(channels)) or 'none'})")
    return None


def _stack(channels: dict, names) -> np.ndarray:
    return np.stack([channels[n].astype(np.float64) for n in names], axis=0)


def _header_matrix(header: dict, key: str, shape) -> Optional[np.ndarray]:
    if key not in header:
        return None
    m = np.asarray(header[key], dtype=np.float64)
    return m if m.shape == shape else None


def _frame_number(path: Path) -> Optional[int]:
    numbers = re.findall(r"(\d+)", path.stem)
    return int(numbers[-1]) if numbers else None


def _read_torchocc(path: Path, layout: Layout) -> _Raw:
    channels, header = _exr(path)
    names = _pick(channels, [("Z",)], path, "depth")
    normal = _pick(channels, [("N.x", "N.y", "N.z")], path, "normal", required=False)
    partial = [c for c in ("N.x", "N.y", "N.z") if c not in channels]
    if normal is None and len(partial) < 3:  # some of the layer: a broken file, not a frame without normals
        raise LayoutError(f"{path}: missing channel {partial[0]!r} of layer 'normal' (the file has "
                          f"{', '.join(sorted(channels))})")
    k = _header_matrix(header, "torchocc.intrinsics", (3, 3))
    pose = _header_matrix(header, "torchocc.world_from_view", (4, 4))
    albedo = _pick(channels, [("albedo.R", "albedo.G", "albedo.B")], path, "albedo", required=False)
    return _Raw(str(path), channels[names[0]].astype(np.float64), "z", None if normal is None else _stack(channels, normal),
                "view_opencv", "signed", k=k, k_source="header 'torchocc.intrinsics'" if k is not None else
                "no 'torchocc.intrinsics' header", world_from_view=pose,
                albedo=None if albedo is None else _stack(channels, albedo),
                roughness=channels["roughness"].astype(np.float64)[None] if "roughness" in channels else None,
                back_depth=channels["Z.back"].astype(np.float64)[None] if "Z.back" in channels else None,
                half_depth=_half(channels, names[0]))


# V-Ray: pass suffixes, matched case-insensitively
_VRAY_POSITION = ("_vraysamplerinfo", "_position")
_VRAY_NORMAL = ("_normal", "_normals", "_vraynormals")
_RGB = [("R", "G", "B"), ("r", "g", "b"), ("X", "Y", "Z"), ("x", "y", "z")]


def _vray_base(stem: str) -> str:
    """A V-Ray frame's base name: the file stem without its pass suffix."""
    for suffix in _VRAY_POSITION + _VRAY_NORMAL:
        if stem.lower().endswith(suffix):
            return stem[: -len(suffix)]
    return stem


@functools.lru_cache(maxsize=64)
def _listing(folder: str, mtime_ns: int) -> dict:
    """``{lower-case stem: path}`` of a folder's EXR files (cached per folder and modification time,
    so that reading each frame of a large sequence does not list the folder again)."""
    return {f.stem.lower(): f for f in sorted(Path(folder).glob("*.exr"))}


def _vray_files(path: Path) -> tuple[str, dict]:
    """The frame's base name and its pass files: ``{"position"|"normal"|"beauty": path}``."""
    base = _vray_base(path.stem)
    listing = _listing(str(path.parent), path.parent.stat().st_mtime_ns)
    found = {}
    key = base.lower()
    if key in listing:
        found["beauty"] = listing[key]
    for role, suffixes in (("position", _VRAY_POSITION), ("normal", _VRAY_NORMAL)):
        for suffix in suffixes:
            if key + suffix in listing:
                found[role] = listing[key + suffix]
                break
    return base, found


def _rgb(channels: dict, path: Path, what: str) -> np.ndarray:
    names = _pick(channels, _RGB, path, what)
    return _stack(channels, names)


def _read_vray(path: Path, layout: Layout) -> _Raw:
    base, files = _vray_files(path)
    if "position" not in files:
        raise LayoutError(f"{path}: vray: no position pass beside it (looked for {base}_Position.exr or "
                          f"{base}_VRaySamplerInfo.exr, any case, in {path.parent})")
    pos_channels, pos_header = _exr(files["position"])
    position = _rgb(pos_channels, files["position"], "position (RGB)")
    normal = None
    if "normal" in files:
        n_channels, _ = _exr(files["normal"])
        normal = _rgb(n_channels, files["normal"], "normal (RGB)")
    headers = [(files["position"], pos_header)] + ([(files["beauty"], _exr(files["beauty"])[1])] if "beauty" in files else [])
    k, k_source, pose = None, "no 'cameraFov' header in " + ", ".join(str(f) for f in files.values()), None
    h, w = position.shape[1:]
    for f, header in headers:
        if "cameraFov" in header:
            fov = float(np.asarray(header["cameraFov"]).reshape(-1)[0])
            k, k_source = k_from_fov(fov, "x", w, h), f"header 'cameraFov' = {fov:g} deg of {f.name}"
            m = _header_matrix(header, "cameraTransform", (4, 4))
            if m is not None:
                # OpenEXR stores M44f for row vectors (translation in the last row); 3ds Max cameras
                # look down their local -z with y up, the OpenGL frame
                if np.allclose(m[:3, 3], 0) and not np.allclose(m[3, :3], 0):
                    m = m.T
                pose = m @ np.diag([1.0, -1.0, -1.0, 1.0])
            break
    return _Raw(str(files["position"]), position, "position", normal, "view_opengl", "unit", position_frame="view_opengl",
                k=k, k_source=k_source, world_from_view=pose)


def _blender_camera(path: Path, layout: Layout) -> tuple[Path, dict]:
    if layout.camera:
        candidates = [Path(layout.camera)]
    else:
        candidates = [path.with_suffix(".json"), path.parent / "camera.json"]
    for c in candidates:
        if c.is_file():
            try:
                return c, json.loads(c.read_text())
            except (OSError, ValueError) as exc:
                raise LayoutError(f"{c}: not a readable camera JSON ({exc})") from exc
    raise LayoutError(f"{path}: blender: no camera JSON (looked for {', '.join(str(c) for c in candidates)}; write one "
                      "with scripts/blender_export_camera.py or set `camera`)")


def _read_blender(path: Path, layout: Layout) -> _Raw:
    channels, header = _exr(path)
    layers = sorted({n[: -len("Depth.Z")].rstrip(".") for n in channels if n.endswith("Depth.Z")})
    if not layers:
        raise LayoutError(f"{path}: blender: no '<ViewLayer>.Depth.Z' channel (enable the Z pass; the file has "
                          f"{', '.join(sorted(channels)[:12])})")
    if layout.view_layer is not None:
        if layout.view_layer not in layers:
            raise LayoutError(f"{path}: blender: no view layer {layout.view_layer!r}; the file has {layers}")
        layer = layout.view_layer
    elif len(layers) > 1:
        raise LayoutError(f"{path}: blender: several view layers {layers}; set `view_layer`")
    else:
        layer = layers[0]
    pre = f"{layer}." if layer else ""
    depth_name = pre + "Depth.Z"
    normal_names = _pick(channels, [tuple(pre + f"Normal.{c}" for c in "XYZ")], path, "normal", required=False)
    albedo_names = _pick(channels, [tuple(pre + f"DiffCol.{c}" for c in "RGB")], path, "albedo", required=False)
    cam_path, cam = _blender_camera(path, layout)
    try:
        k = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
        size = (int(cam["height"]), int(cam["width"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise LayoutError(f"{cam_path}: camera JSON lacks {exc} (schema: docs/gbuffers.md)") from exc
    depth = channels[depth_name].astype(np.float64)
    if depth.shape != size:
        raise LayoutError(f"{path}: the EXR is {depth.shape[1]}x{depth.shape[0]} but {cam_path} describes a "
                          f"{size[1]}x{size[0]} camera")
    pose = None
    frames = cam.get("frames") or {}
    number = _frame_number(path)
    key = str(number) if number is not None else None
    if key in frames:
        pose = np.asarray(frames[key], dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
    elif len(frames) == 1:
        pose = np.asarray(next(iter(frames.values())), dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
    elif normal_names is not None and (layout.normal_frame or "world") == "world":
        raise LayoutError(f"{path}: frame {number}: {cam_path} has no pose for it (its frames: "
                          f"{', '.join(list(frames)[:8]) or 'none'}), and world-space normals need one")
    return _Raw(f"{path}", depth, "z", None if normal_names is None else _stack(channels, normal_names), "world", "signed",
                k=k, k_source=f"{cam_path.name}", world_from_view=pose,
                albedo=None if albedo_names is None else _stack(channels, albedo_names), half_depth=_half(channels, depth_name))


_DEPTH_NAMES = [("Z",), ("depth",), ("Depth",), ("depth.Z",), ("Depth.Z",), ("D",)]
_NORMAL_NAMES = [("N.x", "N.y", "N.z"), ("N.X", "N.Y", "N.Z"), ("normal.x", "normal.y", "normal.z"),
                 ("Normal.X", "Normal.Y", "Normal.Z"), ("normal.R", "normal.G", "normal.B"), ("N.R", "N.G", "N.B")]


def _read_opengl(path: Path, layout: Layout) -> _Raw:
    channels, header = _exr(path)
    names = _pick(channels, _DEPTH_NAMES, path, "depth")
    normal = _pick(channels, _NORMAL_NAMES, path, "normal", required=False)
    k = _header_matrix(header, "torchocc.intrinsics", (3, 3))
    return _Raw(str(path), channels[names[0]].astype(np.float64), "z", None if normal is None else _stack(channels, normal),
                "view_opengl", "signed", k=k, k_source="header 'torchocc.intrinsics'" if k is not None else
                "no intrinsics header", half_depth=_half(channels, names[0]))


def _image(path: Path, what: str) -> tuple[np.ndarray, bool]:
    """``((C,H,W) float64, integer-valued)`` of an EXR or PNG image."""
    if path.suffix.lower() == ".exr":
        channels, _ = _exr(path)
        for names in [("Z",), ("depth",), ("Y",)] + _RGB + [("R",)]:
            if all(n in channels for n in names):
                return _stack(channels, names), False
        first = sorted(channels)[0]
        return channels[first].astype(np.float64)[None], False
    if path.suffix.lower() == ".png":
        try:
            from PIL import Image
        except ImportError as exc:
            raise LayoutError(f"{path}: reading PNG {what} needs Pillow (pip install pillow)") from exc
        with Image.open(path) as im:
            a = np.asarray(im)
        a = a.astype(np.float64)
        return (a[None] if a.ndim == 2 else np.moveaxis(a[..., :3], -1, 0)), True
    raise LayoutError(f"{path}: {what}: expected an .exr or .png image")


def _nerf_json(path: Path, layout: Layout) -> Path:
    if path.suffix.lower() == ".json":
        return path
    if layout.camera:
        return Path(layout.camera)
    for folder in (path.parent, path.parent.parent, path.parent.parent.parent):
        if (folder / "transforms.json").is_file():
            return folder / "transforms.json"
    raise LayoutError(f"{path}: nerf: no transforms.json beside it or up to two folders above; set `camera`")


def _read_nerf(path: Path, layout: Layout, frame: Optional[int] = None) -> _Raw:
    json_path = _nerf_json(path, layout)
    try:
        meta = json.loads(json_path.read_text())
        frames = meta["frames"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LayoutError(f"{json_path}: not a readable transforms.json with 'frames' ({exc})") from exc
    root = json_path.parent
    if path.suffix.lower() == ".json":
        if frame is None:
            raise LayoutError(f"{json_path}: name a frame (read_gbuffer(..., frame=i)) or a depth image of one")
        if not 0 <= frame < len(frames):
            raise LayoutError(f"{json_path}: frame {frame} out of range (it has {len(frames)})")
        index = frame
    else:
        target = path.resolve()
        matches = [i for i, f in enumerate(frames) if "depth_file_path" in f and (root / f["depth_file_path"]).resolve() == target]
        if not matches:
            raise LayoutError(f"{path}: no frame of {json_path} has it as its depth_file_path")
        index = matches[0]
    fr = frames[index]
    source = f"{json_path} frame {index}"
    if "depth_file_path" not in fr:
        raise LayoutError(f"{source}: no 'depth_file_path'")
    depth, integer = _image(root / fr["depth_file_path"], "depth")
    depth = depth[0]
    if integer:
        scale = layout.depth_scale if layout.depth_scale is not None else meta.get("depth_unit_scale_factor")
        if scale is None:
            raise LayoutError(f"{root / fr['depth_file_path']}: an integer depth image needs a scale: set `depth_scale` "
                              "(world units per stored unit) or 'depth_unit_scale_factor' in transforms.json")
        depth = depth * float(scale)
    h, w = depth.shape

    def get(key):
        return fr.get(key, meta.get(key))

    if get("fl_x") is not None:
        fx = float(get("fl_x"))
        fy = float(get("fl_y") if get("fl_y") is not None else fx)
        # transforms.json puts pixel centres at j + 0.5 (instant-ngp, nerfstudio); torchocc at j
        cx = float(get("cx") if get("cx") is not None else w / 2.0) - 0.5
        cy = float(get("cy") if get("cy") is not None else h / 2.0) - 0.5
        k, k_source = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), f"{json_path.name} fl_x/fl_y/cx/cy"
    elif get("camera_angle_x") is not None:
        k = k_from_fov(math.degrees(float(get("camera_angle_x"))), "x", w, h)
        if get("camera_angle_y") is not None:
            k[1, 1] = (h / 2.0) / math.tan(float(get("camera_angle_y")) / 2.0)
        k_source = f"{json_path.name} camera_angle_x"
    else:
        k, k_source = None, f"{json_path.name} has neither fl_x nor camera_angle_x"
    try:
        c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0, 0, 0, 1.0]])
        pose = c2w @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera-to-world -> OpenCV
    except (KeyError, ValueError) as exc:
        raise LayoutError(f"{source}: no usable 'transform_matrix' ({exc})") from exc
    normal, frame_name, encoding = None, "world", "signed"
    if "normal_file_path" in fr:
        if layout.normal_frame is None:
            raise LayoutError(f"{source}: the normal images' frame is not stated: set `normal_frame` (world, "
                              "view_opengl or view_opencv) in the input options")
        normal, integer = _image(root / fr["normal_file_path"], "normals")
        if integer:  # 8- or 16-bit PNG: unit-encoded
            normal = normal / (65535.0 if normal.max() > 255 else 255.0)
            encoding = "unit"
        frame_name = layout.normal_frame
    return _Raw(source, depth, "z", normal, frame_name, encoding, k=k, k_source=k_source, world_from_view=pose)


_READERS = {"torchocc": _read_torchocc, "vray": _read_vray, "blender": _read_blender, "opengl": _read_opengl}


def read_raw(path, layout="torchocc", frame: Optional[int] = None) -> _Raw:
    layout = Layout.of(layout)
    path = Path(path)
    if not path.is_file():
        raise LayoutError(f"{path}: no such file")
    if layout.layout == "nerf":
        return _read_nerf(path, layout, frame)
    return _READERS[layout.layout](path, layout)


def read_frame(path, layout="torchocc", *, frame: Optional[int] = None, dtype=torch.float32, device=None,
               checks: Optional[bool] = None) -> GBuffer:
    """Read one frame in ``layout`` (a name, a mapping of input options or a :class:`Layout`) into
    a batch-1 :class:`~torchocc.GBuffer`, running the consistency checks unless ``checks=False`` (or
    the layout's ``checks: false``). ``path`` names any pass file of the frame (nerf: a depth
    image, or the transforms.json with ``frame``)."""
    layout = Layout.of(layout)
    raw = read_raw(path, layout, frame)
    g = convert(raw, layout, dtype=torch.float64)
    if layout.checks if checks is None else checks:
        check_gbuffer(raw, layout, g)
    return g.to(dtype=dtype, device=device) if device is not None else g.to(dtype)


def frame_files(folder_or_file, layout="torchocc") -> list:
    """The frames of a folder (or one transforms.json) in ``layout``: one source per frame, multi-file
    frames grouped (a V-Ray frame is named by its position pass; a nerf frame as ``json#index``)."""
    layout = Layout.of(layout)
    p = Path(folder_or_file)
    if layout.layout == "nerf":
        json_path = p if p.suffix.lower() == ".json" else p / "transforms.json"
        if not json_path.is_file():
            raise LayoutError(f"{p}: nerf: no transforms.json")
        try:
            count = len(json.loads(json_path.read_text())["frames"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise LayoutError(f"{json_path}: not a readable transforms.json with 'frames' ({exc})") from exc
        return [f"{json_path}#{i}" for i in range(count)]
    return frame_sources(p.rglob("*.exr") if p.is_dir() else [p], layout)


def frame_sources(files, layout) -> list:
    """EXR files as frame sources, sorted: every file, except that a V-Ray frame is its position pass
    alone (its other passes are found beside it when it is read)."""
    layout = Layout.of(layout)
    files = sorted(Path(f) for f in files if not Path(f).name.startswith("."))
    if layout.layout == "vray":
        files = [f for f in files if any(f.stem.lower().endswith(x) for x in _VRAY_POSITION)]
    return [str(f) for f in files]


def read_source(source: str, layout) -> GBuffer:
    """Read a source of :func:`frame_files` (``json#index`` for nerf)."""
    if "#" in source and source.rsplit("#", 1)[0].lower().endswith(".json"):
        path, index = source.rsplit("#", 1)
        return read_frame(path, layout, frame=int(index))
    return read_frame(source, layout)


# ------------------------------------------------------------------------------------ inspect
def guess_layout(path) -> str:
    """The layout a file most likely follows (by its name, channels and header)."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        return "nerf"
    channels, header = _exr(path)
    if "torchocc.intrinsics" in header:
        return "torchocc"
    if any(n.endswith("Depth.Z") for n in channels):
        return "blender"
    if "cameraFov" in header or any(path.stem.lower().endswith(x) for x in _VRAY_POSITION + _VRAY_NORMAL):
        return "vray"
    return "opengl"


def _short(value) -> str:
    a = np.asarray(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if a is not None and a.dtype != object and a.size > 1:
        return np.array2string(a, precision=4, suppress_small=True, max_line_width=200).replace("\n", "")
    text = repr(value)
    return text if len(text) < 100 else text[:97] + "..."


# the attributes every EXR part has (listed once for a single-part file, left out per part of a multi-part one)
_STANDARD_ATTRIBUTES = {"channels", "chunkCount", "compression", "dataWindow", "displayWindow", "lineOrder", "name",
                        "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "tiles", "type", "version",
                        "colorInteropID"}


def describe(path, layout=None, checks: bool = True) -> str:
    """What ``torchocc inspect`` prints for one file: channels, header, the guessed layout and the checks."""
    path = Path(path)
    lines = [f"{path}"]
    if path.suffix.lower() != ".json":
        from .io import read_exr_parts

        parts = read_exr_parts(path)
        for part in parts:
            if len(parts) > 1:
                lines.append(f"  part {part['name']!r} ({part['type']}, {part['size'][0]}x{part['size'][1]}):")
            lines.append("  channels:" if len(parts) == 1 else "    channels:")
            indent = "    " if len(parts) == 1 else "      "
            for name in sorted(part["channels"]):
                a = part["channels"][name]
                finite = a[np.isfinite(a)]
                low, high = (f"{finite.min():.4g}", f"{finite.max():.4g}") if finite.size else ("-", "-")
                extra = f"  {a.size - finite.size} non-finite" if finite.size != a.size else ""
                lines.append(f"{indent}{name:28s} {str(a.dtype):8s} {a.shape[1]}x{a.shape[0]}  min {low}  max {high}{extra}")
            lines.append("  header:" if len(parts) == 1 else "    header:")
            for key in sorted(part["header"]):
                if len(parts) == 1 or key not in _STANDARD_ATTRIBUTES:  # a part's own attributes only
                    lines.append(f"{indent}{key}: {_short(part['header'][key])}")
    guessed = guess_layout(path)
    chosen = Layout.of(layout) if layout is not None else Layout(layout=guessed)
    lines.append(f"  layout: {guessed} (guessed)" + (f"; reading as {chosen.layout}" if chosen.layout != guessed else ""))
    try:
        raw = read_raw(path, chosen, 0 if path.suffix.lower() == ".json" else None)
        g = convert(raw, chosen, dtype=torch.float64)
        h, w = raw.size
        k = g.intrinsics[0].numpy()
        valid = float((g.depth > 0).double().mean())
        lines.append(f"  frame: {w}x{h}, depth ({chosen.depth_kind or raw.depth_kind}) {100 * valid:.1f}% surface, "
                     f"K fx {k[0, 0]:.3f} fy {k[1, 1]:.3f} cx {k[0, 2]:.3f} cy {k[1, 2]:.3f} "
                     f"(horizontal fov {fov_of(k, 'x', w, h):.2f} deg, from {raw.k_source or 'the input options'}), "
                     f"normals {'none (rebuilt from depth)' if raw.normal is None else (chosen.normal_frame or raw.normal_frame)}, "
                     f"pose {'yes' if raw.world_from_view is not None else 'no'}")
        figures = check_gbuffer(raw, chosen, g) if checks else {}
        if checks:
            measured = ", ".join(f"{k} {v:.4g}" for k, v in figures.items())
            lines.append("  checks passed: " + (measured or "nothing to measure (no normals, no position pass)"))
    except (LayoutError, InputError) as exc:
        lines.append(f"  refused: {exc}")
    return "\n".join(lines)

