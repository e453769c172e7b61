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

from ._checks import InputError
from .camera import normals_from_depth, pixel_rays, scale_intrinsics
from .gbuffer import GBuffer
from .options import INPUT_OPTIONS, LAYOUTS

__all__ = ["Layout", "LayoutError", "read_frame", "check_gbuffer", "guess_layout", "describe", "frame_files", "frame_sources",
           "CHECK_LIMITS"]

# The checks' limits. Measured on the eight procedural scenes written as OpenGL files and on
# spheres and box in every layout (tests/test_layouts.py, 64x48): every valid pixel faces the
# camera, | |n| - 1 | <= 5e-8, the median angle between the given normals and the normals of the
# depth <= 5e-5 degrees (flat facets), a position pass reprojects onto its pixel within 1e-3 px.
# The limits leave room for real renders (smooth and bump-mapped shading normals, antialiased
# edges); every wrong convention of the tests lands far outside them (2% facing, a 10-degree
# median angle, a 5 px residual).
CHECK_LIMITS = {
    "facing_fraction": 0.8,  # of the valid pixels with n . V > 0
    "unit_deviation": 0.05,  # median | |n| - 1 |
    "normal_angle_deg": 5.0,  # median angle between the normals and the normals of the depth
    "reprojection_px": 0.1,  # median distance of a reprojected position-pass point from its pixel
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
    return math.degrees(2.0 * math.atan(half / f))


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


def convert(raw: _Raw, layout: Layout, dtype=torch.float32, device=None, **overrides) -> GBuffer:
    """The GBuffer that ``raw`` holds under ``layout`` (``overrides`` replace layout fields: the
    checks use them to try other conventions)."""
    if overrides:
        layout = replace(layout, **overrides)
    kind = layout.depth_kind or raw.depth_kind
    k = _intrinsics(raw, layout)
    h, w = raw.size
    rays = pixel_rays(torch.from_numpy(k)[None], h, w)[0].numpy()  # (3,H,W), unit z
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
                z = d / np.sqrt((rays * rays).sum(0))
            else:  # ndc: an OpenGL depth buffer in [0,1]
                near = layout.near if layout.near is not None else raw.near
                far = layout.far if layout.far is not None else raw.far
                if near is None or far is None:
                    raise LayoutError(f"{raw.source}: an NDC depth buffer needs `near` and `far` in the input options")
                ndc = 2.0 * d - 1.0
                z = 2.0 * near * far / ((far + near) - ndc * (far - near))
                z = np.where(d >= 1.0, 0.0, z)
        background = ~np.isfinite(z) | (z <= 0) | (z >= layout.max_depth)
        if raw.half_depth:
            background |= np.abs(z) >= 65504.0
        z = np.where(background, 0.0, z)
    normal = np.zeros((3, h, w)) if raw.normal is None else raw.normal.astype(np.float64)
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
        normal = np.where(np.isfinite(normal), normal, 0.0)
        normal = np.where(background[None], 0.0, normal)

    def t(a):
        return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(dtype=dtype, device=device)[None]

    back = None if raw.back_depth is None else np.where(np.isfinite(raw.back_depth) & (raw.back_depth > 0),
                                                         raw.back_depth, 0.0)
    try:
        return GBuffer(depth=t(z[None]), normal=t(normal), intrinsics=t(k), albedo=t(raw.albedo),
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


def _angle_deg(g: GBuffer) -> float:
    """Median angle between the given normals and the normals of the depth, over smooth interior pixels."""
    z = g.depth.double()
    mask = _smooth_interior(z)
    n = g.normal.double()
    has = (n * n).sum(1, keepdim=True) > 1e-12
    mask &= has
    if int(mask.sum()) < 16:
        return math.nan
    rebuilt = normals_from_depth(z, g.intrinsics.double())
    cos = (_unit(rebuilt) * _unit(n)).sum(1, keepdim=True).abs().clamp(max=1.0)
    return float(torch.rad2deg(torch.acos(cos[mask])).median())


def _facing(g: GBuffer) -> float:
    n = g.normal.double()
    valid = (g.depth > 0) & ((n * n).sum(1, keepdim=True) > 1e-12)
    if int(valid.sum()) == 0:
        return math.nan
    from .camera import view_vectors

    v = view_vectors(g.intrinsics.double(), g.height, g.width)
    return float(((n * v).sum(1, keepdim=True) > 0)[valid].double().mean())


def _unit_deviation(g: GBuffer) -> float:
    n = g.normal.double()
    valid = (g.depth > 0) & ((n * n).sum(1, keepdim=True) > 1e-12)
    if int(valid.sum()) == 0:
        return math.nan
    return float((n.norm(dim=1, keepdim=True) - 1.0).abs()[valid].median())


def _reprojection_px(raw: _Raw, g: GBuffer, frame: str) -> float:
    """Median distance (pixels) from each pixel to where the intrinsics project its position-pass point."""
    z = g.depth[0, 0].double()
    valid = z > 0
    if int(valid.sum()) == 0:
        return math.nan
    p = torch.from_numpy(_position_cv(raw, frame))
    k = g.intrinsics[0].double()
    u = k[0, 0] * p[0] / z.clamp_min(1e-30) + k[0, 2]
    v = k[1, 1] * p[1] / z.clamp_min(1e-30) + k[1, 2]
    h, w = z.shape
    jj = torch.arange(w, dtype=torch.float64).view(1, w)
    ii = torch.arange(h, dtype=torch.float64).view(h, 1)
    return float(torch.sqrt((u - jj) ** 2 + (v - ii) ** 2)[valid].median())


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
        return math.inf if math.isnan(value) else value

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


def check_gbuffer(raw: _Raw, layout: Layout, g: Optional[GBuffer] = None) -> dict:
    """Measure the consistency figures of a frame (see :data:`CHECK_LIMITS`); raise
    :class:`LayoutError` naming the file, the figure and the likely fix where one fails."""
    k_source = "the input options" if layout.intrinsics is not None or layout.fov is not None else raw.k_source

    def assemble(**o):
        return convert(raw, layout, dtype=torch.float64, **o)

    g = assemble() if g is None else g
    kind = layout.depth_kind or raw.depth_kind
    figures = {}
    if kind == "position":
        figures["reprojection_px"] = _reprojection_px(raw, g, layout.position_frame or raw.position_frame)
    if raw.normal is not None:
        figures["facing_fraction"] = _facing(g)
        figures["unit_deviation"] = _unit_deviation(g)
        figures["normal_angle_deg"] = _angle_deg(g)
    problems = []

    def passes(gb, keys=("facing_fraction", "unit_deviation", "normal_angle_deg")) -> bool:
        got = {"facing_fraction": _facing, "unit_deviation": _unit_deviation, "normal_angle_deg": _angle_deg}
        for key in keys:
            value = got[key](gb)
            if math.isnan(value):
                continue
            if (value < CHECK_LIMITS[key]) if key == "facing_fraction" else (value > CHECK_LIMITS[key]):
                return False
        return True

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

    r = figures.get("reprojection_px")
    if r is not None and not math.isnan(r) and r > CHECK_LIMITS["reprojection_px"]:
        h, w = raw.size
        z = g.depth[0, 0].double()
        p = torch.from_numpy(_position_cv(raw, layout.position_frame or raw.position_frame))
        valid = z > 0
        k = g.intrinsics[0].double()
        x = (p[0] / z.clamp_min(1e-30))[valid]
        du = (torch.arange(w, dtype=torch.float64).view(1, w).expand(h, w)[valid] - k[0, 2])
        fx = float((x * du).sum() / (x * x).sum())  # least squares of u - cx = fx X/Z
        fov = math.degrees(2 * math.atan(w / 2 / fx))
        given = fov_of(k.numpy(), "x", w, h)
        problems.append(f"the position pass reprojects {r:.2f} px from its pixels through the intrinsics (limit "
                        f"{CHECK_LIMITS['reprojection_px']} px): it implies a horizontal field of view of {fov:.2f} deg, "
                        f"the camera gives {given:.2f} deg ({k_source}); set `fov: {fov:.2f}`")
    f = figures.get("facing_fraction")
    u = figures.get("unit_deviation")
    a = figures.get("normal_angle_deg")
    if u is not None and not math.isnan(u) and u > CHECK_LIMITS["unit_deviation"]:
        fix = alternatives([{"normal_encoding": e} for e in encodings] + normal_fixes)
        problems.append(f"the decoded normals are not unit length (median | |n| - 1 | = {u:.3f}, limit "
                        f"{CHECK_LIMITS['unit_deviation']}; read as `normal_encoding: {encoding}`)"
                        + (f"; they are with {fix}" if fix else ""))
    elif f is not None and not math.isnan(f) and f < CHECK_LIMITS["facing_fraction"]:
        fix = alternatives(normal_fixes)
        hint = (f"; they do with {fix}" if fix else
                "; no other normal frame or encoding fixes it (are these normals, and is the pose right?)")
        problems.append(f"only {100 * f:.1f}% of the normals face the camera (read as `normal_frame: {frame}`; "
                        f"expected at least {100 * CHECK_LIMITS['facing_fraction']:.0f}%)" + hint)
    elif a is not None and not math.isnan(a) and a > CHECK_LIMITS["normal_angle_deg"]:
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
        raise LayoutError(f"{raw.source}: " + "; ".join(problems) + " (or set `checks: false` to read it as it is)")
    return figures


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


def describe(path, layout=None, checks: bool = True) -> str:
    """What ``torchocc inspect`` prints for one file: channels, header, the guessed layout and the checks."""
    path = Path(path)
    lines = [f"{path}"]
    if path.suffix.lower() != ".json":
        channels, header = _exr(path)
        lines.append("  channels:")
        for name in sorted(channels):
            a = channels[name]
            lines.append(f"    {name:28s} {str(a.dtype):8s} {a.shape[1]}x{a.shape[0]}  "
                         f"min {np.nanmin(a):.4g}  max {np.nanmax(a):.4g}")
        lines.append("  header:")
        for key in sorted(header):
            lines.append(f"    {key}: {_short(header[key])}")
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
            lines.append("  checks passed: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items()))
    except (LayoutError, InputError) as exc:
        lines.append(f"  refused: {exc}")
    return "\n".join(lines)

