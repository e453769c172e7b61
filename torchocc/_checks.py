"""Input validation shared by every public entry point.

Checks run once at the boundary and raise :class:`InputError` (a ``ValueError``) whose message
names the tensor, what was expected and what came. Value checks (NaN / negative depth) need a
host sync, so they are skipped under ``torch.compile`` and can be switched off globally with
:func:`set_validation` or the environment variable ``TORCHOCC_VALIDATE=0``.
"""

from __future__ import annotations

import contextvars
import os
from contextlib import contextmanager
from typing import Iterator, Sequence

import torch

from ._errors import InputError

__all__ = ["InputError", "set_validation", "validation_enabled", "validation", "FRAME_LIMITS", "frame_figures",
           "frame_problems", "check_frame", "set_audience", "checks_off_hint"]

_VALIDATE = os.environ.get("TORCHOCC_VALIDATE", "1") not in ("0", "false", "False", "")

# Who reads the messages: "python" (the API), "run" (``torchocc run``: a config) or "inspect"
# (``torchocc inspect``). The command line sets it once per process; each says how to turn checks off.
_AUDIENCE = "python"
_HINTS = {
    "python": "torchocc.set_validation(False) turns these checks off",
    "run": "set `input: {checks: false}` in the config to read it as it is",
    "inspect": "--no-checks shows it without the checks",
}


def set_audience(audience: str) -> None:
    """Say who reads the errors: ``"python"``, ``"run"`` or ``"inspect"`` (the CLI sets it)."""
    global _AUDIENCE
    if audience not in _HINTS:
        raise ValueError(f"audience {audience!r}: expected one of {tuple(_HINTS)}")
    _AUDIENCE = audience


def checks_off_hint(python: str | None = None) -> str:
    """How the reader of a message turns the checks off (``python`` overrides the API's text)."""
    if _AUDIENCE == "python" and python is not None:
        return python
    return _HINTS[_AUDIENCE]


def set_validation(enabled: bool) -> None:
    """Turn the value checks (NaN / negative depth, non-finite intrinsics) on or off globally."""
    global _VALIDATE
    _VALIDATE = bool(enabled)


def validation_enabled() -> bool:
    if _is_compiling():
        return False
    local = _LOCAL.get()
    return _VALIDATE if local is None else local


# what `validation(...)` says, for this thread (or task) only: a batch run checks frames in its
# reader threads while the main thread computes on frames it has checked already
_LOCAL: contextvars.ContextVar = contextvars.ContextVar("torchocc_validation", default=None)


@contextmanager
def validation(enabled: bool) -> Iterator[None]:
    """Turn the value checks on or off inside a ``with`` block, in this thread only (other threads
    keep :func:`set_validation`'s setting)."""
    token = _LOCAL.set(bool(enabled))
    try:
        yield
    finally:
        _LOCAL.reset(token)


def _is_compiling() -> bool:
    try:
        return bool(torch.compiler.is_compiling())
    except AttributeError:  # pragma: no cover - old torch
        return False


def check_tensor(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise InputError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise InputError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: torch.Tensor, template: Sequence[str], name: str) -> dict[str, int]:
    """Check ``x.shape`` against a template such as ``["B", "3", "H", "W"]``.

    Letters are free sizes (returned in the dict), digits are fixed sizes.
    """
    if x.dim() != len(template):
        raise InputError(
            f"{name}: expected shape ({', '.join(template)}) with {len(template)} dims, "
            f"got {tuple(x.shape)} with {x.dim()} dims"
        )
    sizes: dict[str, int] = {}
    for axis, (want, got) in enumerate(zip(template, x.shape)):
        if want.isdigit():
            if int(want) != got:
                raise InputError(
                    f"{name}: expected shape ({', '.join(template)}), got {tuple(x.shape)} "
                    f"(dim {axis} must be {want}, is {got})"
                )
        else:
            sizes[want] = int(got)
    return sizes


def check_same(sizes: dict[str, int], other: dict[str, int], name: str, other_name: str) -> None:
    for key, value in other.items():
        if key in sizes and sizes[key] != value:
            raise InputError(
                f"{name}: size {key}={value} does not match {other_name} ({key}={sizes[key]})"
            )


def check_device(x: torch.Tensor, device: torch.device, name: str, ref_name: str) -> None:
    if x.device != device:
        raise InputError(f"{name}: on device {x.device}, but {ref_name} is on {device}")


def check_depth_values(depth: torch.Tensor, name: str = "depth") -> None:
    """docs/conventions.md: NaN or negative depth is invalid input (0 and +inf mean background)."""
    if not validation_enabled():
        return
    problem = _depth_value_problem(depth, name)
    if problem:
        raise InputError(f"{problem} ({checks_off_hint()})")


def _depth_value_problem(depth: torch.Tensor, name: str) -> str | None:
    d = depth.detach()
    nan, neg = torch.isnan(d), d < 0
    if not bool(nan.any() | neg.any()):
        return None
    parts = [f"{int(m.sum())} {what} ({_where(m)})" for m, what in ((nan, "NaN"), (neg, "negative")) if bool(m.any())]
    return (f"{name}: {' and '.join(parts)} value(s) out of {d.numel()}; depth must be view-space z > 0, "
            "with 0 or +inf for background")


def check_finite(x: torch.Tensor, name: str) -> None:
    if not validation_enabled():
        return
    bad = int((~torch.isfinite(x)).sum())
    if bad:
        raise InputError(f"{name}: {bad} non-finite value(s) out of {x.numel()}")


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """docs/conventions.md: half types are computed in float32 inside, float32/float64 as they are."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


# ------------------------------------------------------------------------ one check of a frame
# The limits of the frame checks (docs/gbuffers.md, "What is checked"). Every frame of the
# procedural scenes, rendered plain and supersampled/filtered the way production renderers write
# their passes (scripts/check_calibration.py: 1680 frames), has at least 96.2% of its normals facing
# the camera and a median | |n| - 1 | <= 0.0047 (half storage, normals averaged over a pixel, not
# renormalised); a normal pass in the wrong camera frame faces it at <= 3.2% of the pixels, and a
# [0,1]-encoded one read as signed is off unit length by 0.18 to 0.45.
FRAME_LIMITS = {
    "facing_fraction": 0.8,  # of the surface pixels with a normal, the share with n . V > 0 (at least)
    "unit_deviation": 0.05,  # median | |n| - 1 | over the surface pixels with a normal (at most)
    "zero_normal_fraction": 0.5,  # surface pixels with a zero normal (rebuilt from depth; at most)
}


def _where(mask: torch.Tensor) -> str:
    """``(batch b, row i, column j)`` of the first true pixel of a ``(B,1,H,W)`` mask."""
    index = [int(x) for x in mask.nonzero()[0]]
    b, i, j = (index[0] if mask.dim() == 4 else 0), index[-2], index[-1]
    return f"first at element {b}, row {i}, column {j}" if mask.dim() == 4 and mask.shape[0] > 1 else \
        f"first at row {i}, column {j}"


def _transposed(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.dim() == 4 and b.dim() == 4 and a.shape[-2:] != b.shape[-2:] and a.shape[-2:] == b.shape[-2:][::-1]


def check_frame_shapes(depth: torch.Tensor, normal: torch.Tensor, names=("depth", "normal")) -> dict[str, int]:
    """Shapes, dtypes and devices of a frame's depth ``(B,1,H,W)`` and normals ``(B,3,H,W)``: a
    transposed image is named as such; returns the sizes ``{"B", "H", "W"}``."""
    dn, nn = names
    check_tensor(depth, dn)
    check_tensor(normal, nn)
    if _transposed(depth, normal):
        raise InputError(f"{dn} is {tuple(depth.shape)} and {nn} {tuple(normal.shape)}: one of them is transposed "
                         f"(height and width swapped); images are (B,C,H,W)")
    sizes = check_shape(depth, ["B", "1", "H", "W"], dn)
    if normal.dim() == 4 and normal.shape[1] != 3 and normal.shape[-1] == 3 and normal.shape[1:3] == depth.shape[2:]:
        raise InputError(f"{nn}: {tuple(normal.shape)} is channels-last (B,H,W,3); give (B,3,H,W): normal.permute(0, 3, 1, 2)")
    check_same(sizes, check_shape(normal, ["B", "3", "H", "W"], nn), nn, dn)
    check_device(normal, depth.device, nn, dn)
    return sizes


def frame_figures(depth: torch.Tensor, normal: torch.Tensor | None, intrinsics: torch.Tensor, *,
                  exact: bool = True) -> dict:
    """The figures the frame checks judge: per batch element, the worst one. A figure with nothing
    to measure (no surface pixel, no normal) is absent, never NaN. ``exact=False`` (the checks of
    every computing call) measures the median unit deviation only where it exceeds its limit
    (more than half of the normals off by more than it), else leaves it out."""
    d = depth.detach()
    d = d if d.dtype in (torch.float32, torch.float64) else d.float()
    b, _, h, w = d.shape
    surface = (d > 0) & torch.isfinite(d)  # NaN > 0 is false
    count = surface.flatten(1).sum(1)
    figures: dict = {"surface_fraction": float(count.sum()) / max(d.numel(), 1)}
    if normal is None or not d.numel():
        return figures
    n = normal.detach()
    n = n if n.dtype in (torch.float32, torch.float64) else n.float()
    # per channel, in place (at 3840x2160 a (B,3,H,W) temporary is 100 MB)
    length2 = n[:, 0:1] * n[:, 0:1]
    length2.addcmul_(n[:, 1:2], n[:, 1:2]).addcmul_(n[:, 2:3], n[:, 2:3])  # NaN or inf wherever a component is
    finite = torch.isfinite(length2)
    present = length2 > 1e-12  # false for NaN
    has = surface & present & finite
    zero = (surface & finite & ~present).flatten(1).sum(1)
    with_surface = count > 0
    if bool(with_surface.any()):
        figures["zero_normal_fraction"] = float((zero[with_surface].double() / count[with_surface]).max())
    figures["nonfinite_normals"] = int((surface & ~finite).sum())
    per = has.flatten(1).sum(1)
    ok = per > 0
    if not bool(ok.any()):
        return figures
    k = intrinsics.detach().reshape(-1, 3, 3).to(device=d.device, dtype=n.dtype)
    k = k.expand(b, 3, 3) if k.shape[0] == 1 and b > 1 else k
    jj = torch.arange(w, dtype=n.dtype, device=d.device).view(1, 1, 1, w)
    ii = torch.arange(h, dtype=n.dtype, device=d.device).view(1, 1, h, 1)
    rx = (jj - k[:, 0, 2].view(b, 1, 1, 1)) / k[:, 0, 0].view(b, 1, 1, 1)
    ry = (ii - k[:, 1, 2].view(b, 1, 1, 1)) / k[:, 1, 1].view(b, 1, 1, 1)
    # n . ray < 0: the normal faces the camera (V = -ray / |ray|)
    facing = (n[:, 0:1] * rx).addcmul_(n[:, 1:2], ry).add_(n[:, 2:3]) < 0
    facing &= has
    figures["facing_fraction"] = float((facing.flatten(1).sum(1)[ok].double() / per[ok]).min())
    del facing
    deviation = length2.sqrt_().sub_(1.0).abs_()  # (length2 is not needed beyond this)
    if not exact:
        off = ((deviation > FRAME_LIMITS["unit_deviation"]) & has).flatten(1).sum(1)
        if not bool((2 * off[ok] > per[ok]).any()):
            return figures  # the median is within the limit
    figures["unit_deviation"] = max(float(deviation[e][has[e]].median()) for e in range(b) if bool(ok[e]))
    return figures


def frame_problems(depth: torch.Tensor, normal: torch.Tensor | None, intrinsics: torch.Tensor, *,
                   names=("depth", "normal", "intrinsics"), min_size: int = 1, min_size_reason: str = "",
                   figures: dict | None = None, orientation: bool = True, exact: bool = True,
                   depth_values: bool = True) -> list[str]:
    """Everything wrong with a frame, each as a message naming the tensor, the measured figure and
    what would fix it (empty: the frame is good). The one validation behind :func:`check_frame`,
    the layouts' checks, ``torchocc inspect`` and ``torchocc run``. ``orientation=False`` leaves
    the facing and unit-length verdicts to the caller (the layouts judge the same figures against
    the same limits and add the convention that would fix them). ``depth_values=False`` skips the
    NaN, negative and hole checks of the depth (for ``figures`` from a pass that found none:
    torchocc._kernel_frame.frame_check)."""
    dn, nn, kn = names
    problems = []
    b, _, h, w = depth.shape
    if h < min_size or w < min_size:
        problems.append(f"{dn}: the frame is {w}x{h}; it must be at least {min_size}x{min_size}"
                        + (f" ({min_size_reason})" if min_size_reason else ""))
        return problems
    k = intrinsics.detach().double().reshape(-1, 3, 3)
    if not bool(torch.isfinite(k).all()):
        problems.append(f"{kn}: {int((~torch.isfinite(k)).sum())} non-finite value(s)")
        return problems
    fx, fy, cx, cy = k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]
    if bool((fx <= 0).any() | (fy <= 0).any()):
        e = int(((fx <= 0) | (fy <= 0)).nonzero()[0])
        problems.append(f"{kn}: the focal lengths must be positive (pixels), got fx = {float(fx[e]):g}, "
                        f"fy = {float(fy[e]):g}" + (f" in element {e}" if k.shape[0] > 1 else ""))
        return problems
    if bool(((k[:, 2] - k.new_tensor([0.0, 0.0, 1.0])).abs() > 1e-6).any()):
        problems.append(f"{kn}: the last row must be (0, 0, 1), got {tuple(float(x) for x in k[0, 2])}")
    bad_pp = (cx < -w) | (cx > 2 * w) | (cy < -h) | (cy > 2 * h)
    if bool(bad_pp.any()):
        e = int(bad_pp.nonzero()[0])
        problems.append(f"{kn}: the principal point ({float(cx[e]):g}, {float(cy[e]):g}) is far outside the {w}x{h} "
                        "image (expected near its centre, in pixels): are these intrinsics for another resolution, "
                        "or normalised?")
    d = depth.detach()
    if depth_values:
        problem = _depth_value_problem(d, dn)
        if problem:
            problems.append(problem)
    inf = torch.isinf(d) & (d > 0) if depth_values else None
    if inf is not None and bool(inf.any()) and h >= 3 and w >= 3:
        surf = (torch.isfinite(d) & (d > 0)).float()
        around = torch.nn.functional.max_pool2d(-surf, 3, stride=1, padding=1)  # -min of the 3x3 window
        inner = torch.nn.functional.avg_pool2d(surf, 3, stride=1, padding=1, count_include_pad=False) * 9 - surf
        holes = inf & (inner >= 8 - 1e-3) & (around < 0.5)  # every neighbour a surface
        if bool(holes.any()):
            problems.append(f"{dn}: {int(holes.sum())} +inf pixel(s) inside surfaces ({_where(holes)}), every neighbour "
                            "a surface: +inf means background, so these are holes in the depth pass (a failed "
                            "sample or a division by zero?); write real depths there")
    figures = frame_figures(depth, normal, intrinsics, exact=exact) if figures is None else figures
    if normal is not None:
        if figures.get("nonfinite_normals", 0):
            problems.append(f"{nn}: {figures['nonfinite_normals']} non-finite value(s) at surface pixels")
        z = figures.get("zero_normal_fraction")
        if z is not None and z > FRAME_LIMITS["zero_normal_fraction"]:
            problems.append(f"{nn}: zero at {100 * z:.1f}% of the surface pixels (limit "
                            f"{100 * FRAME_LIMITS['zero_normal_fraction']:.0f}%): an empty normal pass? To rebuild "
                            "every normal from the depth, pass torchocc.camera.normals_from_depth(depth, K)")
        u = figures.get("unit_deviation") if orientation else None
        if u is not None and u > FRAME_LIMITS["unit_deviation"]:
            problems.append(f"{nn}: not unit length (median | |n| - 1 | = {u:.3f}, limit {FRAME_LIMITS['unit_deviation']}): "
                            "normals stored as n * 0.5 + 0.5 decode as 2 n - 1")
        f = figures.get("facing_fraction") if orientation else None
        if f is not None and f < FRAME_LIMITS["facing_fraction"] and (u is None or u <= FRAME_LIMITS["unit_deviation"]):
            problems.append(f"{nn}: only {100 * f:.1f}% of the normals face the camera (expected at least "
                            f"{100 * FRAME_LIMITS['facing_fraction']:.0f}%): view-space normals in the OpenCV frame "
                            "(x right, y down, z forward) are expected; OpenGL-frame normals convert by negating y and z")
    return problems


def check_frame(depth: torch.Tensor, normal: torch.Tensor | None, intrinsics: torch.Tensor, *,
                names=("depth", "normal", "intrinsics"), min_size: int = 1, min_size_reason: str = "",
                prechecked=None) -> None:
    """Raise :class:`InputError` listing every problem :func:`frame_problems` finds (value checks:
    skipped under ``torch.compile`` or with validation off; a frame smaller than ``min_size`` is
    always refused). ``prechecked``: ``None``, or a function of ``(depth, normal, intrinsics)``
    that returns the figures of a frame whose depth values it found clean, or ``None`` where the
    tensor ops must look (torchocc._kernel_frame.frame_check)."""
    h, w = depth.shape[-2:]
    if h < min_size or w < min_size:
        raise InputError(frame_problems(depth, None, intrinsics, names=names, min_size=min_size,
                                        min_size_reason=min_size_reason)[0])
    if not validation_enabled():
        return
    figures = None if prechecked is None or normal is None else prechecked(depth, normal, intrinsics)
    problems = frame_problems(depth, normal, intrinsics, names=names, exact=False, figures=figures,
                              depth_values=figures is None)
    if problems:
        raise InputError("; ".join(problems) + f" ({checks_off_hint()})")
