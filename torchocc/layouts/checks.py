"""The consistency checks of a frame read through a layout (docs/gbuffers.md, "What is checked"):
the figures, their limits and the conventions that would fix a failing one."""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
import torch

from .._checks import FRAME_LIMITS, checks_off_hint, frame_figures, frame_problems
from ..camera import normals_from_depth, scale_intrinsics
from ..gbuffer import GBuffer
from ..options import NORMAL_ENCODINGS, NORMAL_FRAMES
from .conventions import Layout, LayoutError, _intrinsics, _position_cv, _Raw, _view_z, convert, fov_of

__all__ = ["CHECK_LIMITS", "check_gbuffer"]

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


def _unit(n: torch.Tensor) -> torch.Tensor:
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _smooth_interior(z: torch.Tensor, tolerance: float = 0.1) -> torch.Tensor:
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
    # (10% of 1/z's second difference: a jittered sample per pixel moves it by a few percent on a plane)
    mask = _smooth_interior(z)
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
    return _normal_subset(frame_figures(g.depth, g.normal, g.intrinsics))


def _normal_subset(figures: dict) -> dict:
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
    return _Checker(raw, layout, g).run()


class _Checker:
    """The checks of one frame: its figures, the problems they show and the fixes that pass."""

    def __init__(self, raw: _Raw, layout: Layout, g: Optional[GBuffer]) -> None:
        self.raw, self.layout = raw, layout
        self.k_source = "the input options" if layout.intrinsics is not None or layout.fov is not None else raw.k_source
        self.g = self.assemble() if g is None else g
        self.kind = layout.depth_kind or raw.depth_kind
        self.frame = layout.normal_frame or raw.normal_frame
        self.encoding = layout.normal_encoding or raw.normal_encoding
        self.position_frame = layout.position_frame or raw.position_frame
        self.frames = [f for f in NORMAL_FRAMES if f != self.frame]
        self.encodings = [e for e in NORMAL_ENCODINGS if e != self.encoding]
        self.normal_fixes = [{"normal_frame": f} for f in self.frames] + [{"normal_encoding": e} for e in self.encodings] \
            + [{"normal_frame": f, "normal_encoding": e} for f in self.frames for e in self.encodings]

    def assemble(self, **overrides) -> GBuffer:
        return convert(self.raw, self.layout, dtype=torch.float64, **overrides)

    def run(self) -> dict:
        figures = self.figures(self.frame_checks())
        problems = [p for p in (self.position_problem(figures), self.normal_problem(figures)) if p]
        if problems:
            raise LayoutError(f"{self.raw.source}: " + "; ".join(problems)
                              + f" ({checks_off_hint(python='read_gbuffer(..., checks=False) reads it as it is')})")
        return _judged(figures)

    def frame_checks(self) -> dict:
        """The checks of every frame, on the depth as stored (background: 0, +inf, or beyond
        max_depth / 65504; an isolated +inf stays: it is a hole, not background); their figures.
        Where they pass, that depth has the converted frame's surface pixels, so the normals'
        figures are the converted frame's too."""
        raw, layout, g = self.raw, self.layout, self.g
        with np.errstate(invalid="ignore"):
            z = torch.from_numpy(_view_z(raw, layout, g.intrinsics[0].double().numpy()))[None, None]
        finite = torch.isfinite(z)
        stored_background = finite & ((z >= layout.max_depth) | ((z.abs() >= 65504.0) if raw.half_depth else False))
        z = torch.where(stored_background, torch.zeros_like(z), z)
        normal = g.normal if raw.normal is not None else None
        measured = frame_figures(z, normal, g.intrinsics)
        problems = frame_problems(z, normal, g.intrinsics, figures=measured, orientation=False)
        if problems:
            raise LayoutError(f"{raw.source}: " + "; ".join(problems)
                              + f" ({checks_off_hint(python='read_gbuffer(..., checks=False) reads it as it is')})")
        return measured

    def figures(self, measured: dict) -> dict:
        figures = {}
        if self.kind == "position":
            figures.update(_position_figures(self.raw, self.g, self.position_frame))
        if self.raw.normal is not None:
            figures.update(_normal_subset(measured))
            angle = _angle_deg(self.g)
            if angle is not None:
                figures["normal_angle_deg"] = angle
        return figures

    def passes(self, gb: GBuffer, keys=("facing_fraction", "unit_deviation", "normal_angle_deg")) -> bool:
        got = {**_normal_figures(gb), "normal_angle_deg": _angle_deg(gb)}
        return not any(_fails(key, got.get(key)) for key in keys)

    def alternatives(self, candidates) -> Optional[str]:
        """The first override (as 'key: value' text) under which every normal check passes."""
        for override in candidates:
            try:
                if self.passes(self.assemble(**override)):
                    return ", ".join(f"`{k}: {v}`" for k, v in override.items())
            except LayoutError:
                continue
        return None

    def position_problem(self, figures: dict) -> Optional[str]:
        if _fails("fit_residual_px", figures.get("fit_residual_px")):
            other = "view_opencv" if self.position_frame == "view_opengl" else "view_opengl"
            return (f"the position pass is not a pinhole camera's view: through the best-fitting one its points "
                    f"lie a median {figures['fit_residual_px']:.2f} px from their pixels (limit "
                    f"{CHECK_LIMITS['fit_residual_px']} px; read as `position_frame: {self.position_frame}`): "
                    f"world-space positions? (camera-space points are expected; or `position_frame: {other}`)")
        if not (_fails("focal_error", figures.get("focal_error")) or
                _fails("principal_offset_px", figures.get("principal_offset_px"))):
            return None
        h, w = self.raw.size
        fx, fy, cx, cy = figures["_fit"]
        k = self.g.intrinsics[0].double().numpy()
        fix = _position_fix(self.raw, self.layout, self.g, figures["_fit"], self.position_frame)
        fitted = fov_of(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), "x", w, h)
        return (f"the position pass implies another camera than the intrinsics: focal length {fx:.3f} px "
                f"(horizontal field of view {fitted:.3f} deg) and principal point ({cx:.3f}, {cy:.3f}); the camera "
                f"gives {k[0, 0]:.3f} px ({fov_of(k, 'x', w, h):.3f} deg) and ({k[0, 2]:.3f}, {k[1, 2]:.3f}) from "
                f"{self.k_source} (limits: {100 * CHECK_LIMITS['focal_error']:.1f}% focal, "
                f"{CHECK_LIMITS['principal_offset_px']} px)" + (f"; set {fix}" if fix else ""))

    def normal_problem(self, figures: dict) -> Optional[str]:
        f, u, a = (figures.get(k) for k in ("facing_fraction", "unit_deviation", "normal_angle_deg"))
        if _fails("unit_deviation", u):
            fix = self.alternatives([{"normal_encoding": e} for e in self.encodings] + self.normal_fixes)
            return (f"the decoded normals are not unit length (median | |n| - 1 | = {u:.3f}, limit "
                    f"{CHECK_LIMITS['unit_deviation']}; read as `normal_encoding: {self.encoding}`)"
                    + (f"; they are with {fix}" if fix else ""))
        if _fails("facing_fraction", f):
            fix = self.alternatives(self.normal_fixes)
            hint = (f"; they do with {fix}" if fix else
                    "; no other normal frame or encoding fixes it (are these normals, and is the pose right?)")
            return (f"only {100 * f:.1f}% of the normals face the camera (read as `normal_frame: {self.frame}`; "
                    f"expected at least {100 * CHECK_LIMITS['facing_fraction']:.0f}%)" + hint)
        if _fails("normal_angle_deg", a):
            fixes = self.angle_fixes()
            return (f"the depth and the normals disagree: median angle {a:.1f} deg between the normals and the normals "
                    f"of the depth (limit {CHECK_LIMITS['normal_angle_deg']} deg; depth read as `depth_kind: {self.kind}`)"
                    + (f"; they agree with {fixes[0]}" if fixes else
                       "; neither the depth kind, the normal frame nor the field of view explains it"))
        return None

    def angle_fixes(self) -> list:
        """What makes the depth and the normals agree: the other depth kind, another normal frame,
        or the field of view the search finds."""
        fixes = []
        # the two kinds a single-channel depth is confused between (a position pass or NDC buffer is unambiguous)
        for other in [d for d in ("z", "ray_distance") if d != self.kind and self.kind in ("z", "ray_distance")]:
            if self.passes(self.assemble(depth_kind=other), ("normal_angle_deg",)):
                looks = "distance along the ray" if other == "ray_distance" else "view z"
                fixes.append(f"`depth_kind: {other}` (the depth looks like {looks})")
        if not fixes:
            frame_fix = self.alternatives([{"normal_frame": fr} for fr in self.frames])
            if frame_fix:
                fixes.append(frame_fix)
        if not fixes:
            scale, angle = _fov_search(self.raw, self.layout, self.assemble)
            if angle <= CHECK_LIMITS["normal_angle_deg"] and abs(scale - 1.0) > 0.01:
                h, w = self.raw.size
                k = _intrinsics(self.raw, self.layout).copy()
                k[0, 0] *= scale
                given = fov_of(_intrinsics(self.raw, self.layout), "x", w, h)
                fixes.append(f"`fov: {fov_of(k, 'x', w, h):.1f}` (the depth and normals agree, median {angle:.2f} deg, "
                             f"at a horizontal field of view of {fov_of(k, 'x', w, h):.1f} deg; the camera gives "
                             f"{given:.1f} deg from {self.k_source})")
        return fixes
