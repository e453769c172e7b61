"""GTAO: cosine-weighted horizon-based ambient occlusion (Jimenez et al. 2016, §3-§4).

The estimator follows the paper's Algorithm 1 and SPEC §2 step by step. Notation:
``P`` the pixel's view-space point, ``V = -P/|P|``, ``N`` the normal, a slice is the plane that
holds ``V`` and a screen direction; ``t`` is the slice's in-plane tangent (perpendicular to ``V``),
``a`` its normal, ``n_p`` the normal projected into the slice, ``gamma`` its signed angle from ``V``.

Where torchocc departs from the engines (each is measured, see the README):

* **Azimuth sampling.** Slices are spaced uniformly in the azimuth ``psi`` around ``V`` and the
  screen direction is derived from the slice plane, instead of spacing them uniformly in screen
  angle ``phi``. Screen-uniform ``phi`` is not uniform in ``psi`` off-axis
  (``dpsi/dphi = |V_z| fx fy / (... )``, SPEC §2), which biases engines by ~1% at 60 degrees and
  more at wide fov; uniform ``psi`` makes every slice weigh the same and an unoccluded pixel
  exactly 1 at any pixel of any field of view, also with one noisy slice per pixel.
* **Horizon cosines from homogeneous points.** A sample at screen position ``q`` with inverse
  depth ``iz`` gives ``S - P ∝ r_q - iz P`` (``r_q`` the pixel ray with unit z), so background
  samples (``iz = 0``) are points at infinity and need no special case.
* **Depth reads.** ``depth_sampling`` picks nearest texel, bilinear in z, or bilinear in ``1/z``
  (default): a plane's ``1/z`` is affine in screen space, so bilinear ``1/z`` reconstructs planes
  exactly between texel centres.

Memory: the horizon search loops over slices and steps, holding O(H*W) temporaries whatever the
step count; nothing of size (slices x steps x H x W) is ever built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Union

import torch
import torch.nn as nn

from ._checks import InputError, check_depth_values, check_same, check_shape, check_tensor, compute_dtype
from .camera import batch_intrinsics, pixel_rays, prepare_normals, valid_depth

__all__ = ["GTAOResult", "gtao", "GTAO", "PRESETS", "paper_noise", "DEPTH_SAMPLING", "NOISE", "WEIGHTING"]

DEPTH_SAMPLING = ("nearest", "bilinear", "bilinear_inv")
NOISE = ("none", "paper", "r2")
WEIGHTING = ("cosine", "uniform")
FALLOFF_SHAPES = ("linear", "smooth")

# Paper §5 / slides, as read in HDRP and the notes (notes/anchors-gtao.md §1, "Noise"):
# temporal rotations in turns of pi, indexed frame % 6, and offsets indexed (frame // 6) % 4.
_PAPER_ROTATIONS = (60.0 / 360.0, 300.0 / 360.0, 180.0 / 360.0, 240.0 / 360.0, 120.0 / 360.0, 0.0)
_PAPER_OFFSETS = (0.0, 0.5, 0.25, 0.75)
# R2 sequence constants (Roberts 2018, as XeGTAO uses): 1/g, 1/g^2 with g the plastic number.
_R2 = (0.7548776662466927, 0.5698402909980532)


@dataclass(frozen=True)
class GTAOResult:
    """Output of :func:`gtao`.

    Attributes:
        visibility: ``(B,1,H,W)`` in [0,1]; 1 = unoccluded, also at background pixels.
        bent_normal: ``(B,3,H,W)`` unit view-space bent normal, or ``None`` when not requested.
    """

    visibility: torch.Tensor
    bent_normal: Optional[torch.Tensor] = None


# Defaults chosen by minimising the mean MAE against the Embree mesh ground truth over the six
# procedural scenes at radii 0.5 and 1.0 (coordinate search, as XeGTAO auto-tuned; the meshes of
# ../shared/meshes held out): `python scripts/gtao_vs_raytraced.py`, docs/results/gtao_vs_raytraced.md.
# A short linear falloff (the last 20% of the radius) with a search radius 1.2x the AO radius,
# evenly spaced steps (power 1 edged out XeGTAO's quadratic spacing) and no thickness heuristic
# (its step-invariant form did not lower the mean error).
DEFAULTS: dict = dict(falloff=0.2, thickness=0.0, radius_scale=1.2, step_power=1.0, depth_sampling="bilinear_inv",
                      falloff_shape="linear")

# Named presets: slices x steps per side. "paper" is the paper's production setting (1 slice,
# 6 steps per side, spatio-temporal noise; meant for half resolution + denoising, XeGTAO README).
PRESETS: dict[str, dict] = {
    "low": dict(slices=2, steps=4),
    "medium": dict(slices=3, steps=6),
    "high": dict(slices=4, steps=8),
    "ultra": dict(slices=8, steps=16),
    "paper": dict(slices=1, steps=6, noise="paper"),
    "reference": dict(slices=32, steps=64),
}


def paper_noise(height: int, width: int, frame, device=None, dtype=torch.float32):
    """The paper's spatio-temporal noise: ``(direction, offset)`` in [0,1), each ``(B|1,1,H,W)``.

    Spatial 4x4 tile (slides; HDRP's reading with ``y & 3``): direction
    ``(4*((x+y)&3) + (y&3))/16``, step offset ``0.25*((y-x)&3)``. Temporal: the direction is
    rotated by ``{60,300,180,240,120,0}/360`` turns (``frame % 6``) and the offset shifted by
    ``{0,0.5,0.25,0.75}`` (``(frame // 6) % 4``): a 24-frame cycle.
    """
    x = torch.arange(width, device=device).view(1, 1, 1, width)
    y = torch.arange(height, device=device).view(1, 1, height, 1)
    spatial_dir = (4 * ((x + y) & 3) + (y & 3)).to(dtype) / 16.0
    spatial_off = 0.25 * ((y - x) & 3).to(dtype)
    f = torch.as_tensor(frame, device=device).reshape(-1, 1, 1, 1).long()
    rot = torch.tensor(_PAPER_ROTATIONS, dtype=dtype, device=device)[f % 6]
    off = torch.tensor(_PAPER_OFFSETS, dtype=dtype, device=device)[(f // 6) % 4]
    return torch.frac(spatial_dir + rot), torch.frac(spatial_off + off)


def r2_noise(height: int, width: int, frame, device=None, dtype=torch.float32):
    """torchocc's noise: the paper's 4x4 tile, rotated every frame by the R2 sequence.

    Each frame the 16 pixels of a tile hold 16 evenly spaced directions (what a 4x4 filter
    gathers), like the paper; the per-frame rotation and step offset come from the 2-D R2
    low-discrepancy sequence (Roberts 2018, as XeGTAO uses) instead of a 6 x 4 table, so
    frames never repeat and any number of accumulated frames is well spread (the paper's
    table gives 48 distinct directions over its 24 frames, each twice).
    """
    x = torch.arange(width, device=device).view(1, 1, 1, width)
    y = torch.arange(height, device=device).view(1, 1, height, 1)
    spatial_dir = (4 * ((x + y) & 3) + (y & 3)).to(dtype) / 16.0
    spatial_off = 0.25 * ((y - x) & 3).to(dtype)
    f = torch.as_tensor(frame, device=device).reshape(-1, 1, 1, 1).to(torch.float64)
    rotation = torch.frac(0.5 + f * _R2[0]).to(dtype)
    offset = torch.frac(0.5 + f * _R2[1]).to(dtype)
    return torch.frac(spatial_dir + rotation), torch.frac(spatial_off + offset)


def _noise(kind: str, height: int, width: int, frame, device, dtype):
    if kind == "none":
        half = torch.full((1, 1, 1, 1), 0.5, device=device, dtype=dtype)
        return half, half
    if kind == "paper":
        return paper_noise(height, width, frame, device, dtype)
    return r2_noise(height, width, frame, device, dtype)


def _safe_normalize(x: torch.Tensor, dim: int = 1, eps: float = 1e-12) -> torch.Tensor:
    return x * torch.rsqrt((x * x).sum(dim=dim, keepdim=True) + eps)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=1, keepdim=True)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    bx, by, bz = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return torch.cat([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=1)


class _DepthReader:
    """Reads the inverse-depth buffer at fractional pixel positions (one of DEPTH_SAMPLING)."""

    def __init__(self, inv_depth: torch.Tensor, depth: torch.Tensor, mode: str):
        b, _, h, w = inv_depth.shape
        self.h, self.w, self.mode = h, w, mode
        self.flat_iz = inv_depth.reshape(b, h * w)
        self.flat_z = depth.reshape(b, h * w) if mode == "bilinear" else None

    def _gather(self, flat: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        idx = (y * self.w + x).reshape(x.shape[0], -1)
        return torch.gather(flat, 1, idx).reshape(x.shape)

    def read(self, u: torch.Tensor, v: torch.Tensor):
        """Return ``(iz, u_used, v_used, hit)`` at screen points inside ``[0,W-1] x [0,H-1]``.

        ``hit`` is false where the sample reads no surface; such samples carry no occluder.
        ``nearest`` reads the nearest texel (and returns that texel's own centre); the bilinear
        modes interpolate inside quads whose four texels all hold a surface.
        """
        w, h = self.w, self.h
        if self.mode == "nearest":
            xn = torch.round(u).clamp(0, w - 1)
            yn = torch.round(v).clamp(0, h - 1)
            iz_near = self._gather(self.flat_iz, xn.long(), yn.long())
            return iz_near, xn, yn, iz_near > 0
        x0f = torch.floor(u).clamp(0, max(w - 2, 0))
        y0f = torch.floor(v).clamp(0, max(h - 2, 0))
        fx = (u - x0f).clamp(0.0, 1.0)
        fy = (v - y0f).clamp(0.0, 1.0)
        x0, y0 = x0f.long(), y0f.long()
        x1 = (x0 + 1).clamp(max=w - 1)
        y1 = (y0 + 1).clamp(max=h - 1)
        taps = (
            ((1 - fx) * (1 - fy), x0, y0),
            (fx * (1 - fy), x1, y0),
            ((1 - fx) * fy, x0, y1),
            (fx * fy, x1, y1),
        )
        source = self.flat_iz if self.mode == "bilinear_inv" else self.flat_z
        value = torch.zeros_like(u)
        complete = torch.ones_like(u, dtype=torch.bool)
        for wt, xi, yi in taps:
            complete = complete & (self._gather(self.flat_iz, xi, yi) > 0)
            value = value + wt * self._gather(source, xi, yi)
        iz = value if self.mode == "bilinear_inv" else 1.0 / value.clamp_min(1e-30)
        # The interpolated surface exists only inside quads whose four texels hold a surface: a
        # sample in a quad with a background corner carries no occluder. (Reading the nearest
        # texel there instead puts the sample off the slice plane, which occludes even an
        # open plane along its silhouette; measured in tests/test_gtao.py.)
        return iz, u, v, complete


def _arc_cosine(h: torch.Tensor, gamma: torch.Tensor, sin_g: torch.Tensor, cos_g: torch.Tensor) -> torch.Tensor:
    # Paper Eq. 7 (per side): ∫_0^h cos(θ-γ)|sin θ| dθ = ¼(−cos(2h−γ) + cos γ + 2h sin γ).
    return 0.25 * (-torch.cos(2.0 * h - gamma) + cos_g + 2.0 * h * sin_g)


def _bent_slice(h0: torch.Tensor, h1: torch.Tensor, n: torch.Tensor):
    # Paper Algorithm 2 (as in XeGTAO): components of ∫ ω cos(θ−n)|sin θ| dθ over [h0, h1]
    # along the slice tangent (t0) and along V (t1); checked against quadrature in the tests.
    t0 = (
        6 * torch.sin(h0 - n) - torch.sin(3 * h0 - n) + 6 * torch.sin(h1 - n) - torch.sin(3 * h1 - n)
        + 16 * torch.sin(n) - 3 * (torch.sin(h0 + n) + torch.sin(h1 + n))
    ) / 12
    t1 = (-torch.cos(3 * h0 - n) - torch.cos(3 * h1 - n) + 8 * torch.cos(n) - 3 * (torch.cos(h0 + n) + torch.cos(h1 + n))) / 12
    return t0, t1


def _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                      radius_scale=1.0, falloff_shape="linear"):
    if not isinstance(slices, int) or isinstance(slices, bool) or slices < 1:
        raise InputError(f"slices: expected an integer >= 1, got {slices!r}")
    if not (steps == "all" or (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1)):
        raise InputError(f"steps: expected an integer >= 1 or 'all', got {steps!r}")
    if not (isinstance(radius, (int, float)) and radius >= 0 and not math.isnan(radius)):
        raise InputError(f"radius: expected a number >= 0 (math.inf allowed), got {radius!r}")
    if not (0.0 <= falloff <= 1.0):
        raise InputError(f"falloff: expected a fraction of the radius in [0, 1], got {falloff!r}")
    if not (0.0 <= thickness < 1.0):
        raise InputError(f"thickness: expected a blend factor in [0, 1), got {thickness!r}")
    if weighting not in WEIGHTING:
        raise InputError(f"weighting: expected one of {WEIGHTING}, got {weighting!r}")
    if noise not in NOISE:
        raise InputError(f"noise: expected one of {NOISE}, got {noise!r}")
    if not (max_radius_px > 0):
        raise InputError(f"max_radius_px: expected a positive number of pixels, got {max_radius_px!r}")
    if depth_sampling not in DEPTH_SAMPLING:
        raise InputError(f"depth_sampling: expected one of {DEPTH_SAMPLING}, got {depth_sampling!r}")
    if not (step_power >= 1.0):
        raise InputError(f"step_power: expected a number >= 1, got {step_power!r}")
    if not (radius_scale > 0 and math.isfinite(radius_scale)):
        raise InputError(f"radius_scale: expected a positive finite number, got {radius_scale!r}")
    if falloff_shape not in FALLOFF_SHAPES:
        raise InputError(f"falloff_shape: expected one of {FALLOFF_SHAPES}, got {falloff_shape!r}")


def gtao(
    depth: torch.Tensor,
    normal: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    radius: float = 1.0,
    slices: int = 4,
    steps: Union[int, str] = 8,
    falloff: float = DEFAULTS["falloff"],
    thickness: float = DEFAULTS["thickness"],
    weighting: str = "cosine",
    noise: str = "none",
    frame: Union[int, torch.Tensor] = 0,
    max_radius_px: float = 256.0,
    bent_normals: bool = False,
    depth_sampling: str = DEFAULTS["depth_sampling"],
    step_power: float = DEFAULTS["step_power"],
    radius_scale: float = DEFAULTS["radius_scale"],
    falloff_shape: str = "linear",
    clamp: bool = True,
    chunk_pixels: int = 1 << 19,
) -> GTAOResult:
    """Ground-truth ambient occlusion from a depth buffer and normals.

    Args:
        depth: ``(B,1,H,W)`` view-space z; 0 or +inf = background (visibility 1).
        normal: ``(B,3,H,W)`` view-space normals (normalised; back-facing ones flipped;
            zero-length ones rebuilt from depth).
        intrinsics: ``(B,3,3)`` or ``(3,3)``.
        radius: world-space search radius; ``math.inf`` searches each slice to the image border.
        slices: slices per pixel, spaced uniformly in azimuth around ``V``.
        steps: samples per side of each slice, or ``"all"`` for every pixel along the slice.
        falloff: fraction of ``radius`` over which a sample's weight fades to 0 (0 = hard cut);
            faded samples blend toward the tangent-plane horizon (XeGTAO's choice).
        thickness: paper §4.3 heuristic: 0 = pure heightfield; otherwise a horizon relaxes
            toward the samples below it, by this fraction of the gap per search radius of
            samples (per screen distance, so the result does not depend on the step count).
        weighting: ``"cosine"`` (the paper) or ``"uniform"`` (HBAO-style baseline).
        noise: ``"none"``, ``"paper"`` (4x4 tile + temporal rotations/offsets by ``frame``) or
            ``"r2"`` (the same 16 strata filled by the R2 sequence over frames).
        frame: frame index for temporal noise (int or ``(B,)`` tensor).
        max_radius_px: clamp of the projected radius in pixels (ignored for ``radius=inf``).
        bent_normals: also return the bent normal (paper Algorithm 2).
        depth_sampling: ``"nearest"``, ``"bilinear"`` (in z) or ``"bilinear_inv"`` (in 1/z).
        step_power: sample distribution exponent: step k sits at ``((k+offset)/steps)**power``
            of the radius (XeGTAO's SampleDistributionPower); unused for ``steps="all"``.
        radius_scale: the horizon search reaches ``radius * radius_scale`` (XeGTAO's
            RadiusMultiplier): a heuristic that compensates the heightfield's missing geometry,
            tuned against the mesh ground truth (see the README).
        falloff_shape: ``"linear"`` ramp of the falloff weight (XeGTAO) or ``"smooth"`` (its smoothstep).
        chunk_pixels: pixels per chunk of rows in the horizon search (0 = the whole image at
            once): bounds the peak memory; results do not depend on it.
        clamp: clamp the visibility to [0,1] (default). The estimate never exceeds 1, but a few
            noisy slices of a heavily occluded pixel can fall below 0; denoisers that average
            noisy estimates (``clamp=False``) clamp after averaging to stay unbiased.

    Returns:
        :class:`GTAOResult` with ``visibility (B,1,H,W)`` and optionally ``bent_normal (B,3,H,W)``,
        in the input dtype (half inputs are computed in float32).

    Shape:
        depth ``(B,1,H,W)``, normal ``(B,3,H,W)``, intrinsics ``(B,3,3)`` or ``(3,3)``.

    Example:
        >>> import torch, torchocc
        >>> depth = torch.full((1, 1, 8, 8), 2.0)
        >>> normal = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, 8, 8)
        >>> K = torchocc.camera.intrinsics_from_fov(1.0, 8, 8)
        >>> torchocc.gtao(depth, normal, K).visibility.shape
        torch.Size([1, 1, 8, 8])
    """
    _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                      radius_scale, falloff_shape)
    check_tensor(depth, "depth")
    check_tensor(normal, "normal")
    sizes = check_shape(depth, ["B", "1", "H", "W"], "depth")
    check_same(sizes, check_shape(normal, ["B", "3", "H", "W"], "normal"), "normal", "depth")
    if normal.device != depth.device:
        raise InputError(f"normal: on device {normal.device}, but depth is on {depth.device}")
    check_depth_values(depth, "depth")
    out_dtype = depth.dtype
    work = compute_dtype(out_dtype)
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=depth.device, dtype=work)
    z = depth.to(work)
    n_in = normal.to(work)
    return _gtao_impl(
        z, n_in, k, radius=float(radius) * float(radius_scale), slices=slices, steps=steps, falloff=float(falloff),
        thickness=float(thickness), weighting=weighting, noise=noise, frame=frame,
        max_radius_px=float(max_radius_px), bent_normals=bent_normals, depth_sampling=depth_sampling,
        step_power=float(step_power), falloff_shape=falloff_shape, clamp=bool(clamp), out_dtype=out_dtype,
        chunk_pixels=int(chunk_pixels),
    )


def _gtao_impl(
    z, normal, k, *, radius, slices, steps, falloff, thickness, weighting, noise, frame, max_radius_px,
    bent_normals, depth_sampling, step_power, falloff_shape, clamp, out_dtype, chunk_pixels,
) -> GTAOResult:
    b, _, h, w = z.shape
    dtype, device = z.dtype, z.device
    # Floors for norms and divisions: small enough to be invisible in the result, large enough
    # that their squares stay finite in gradients (no 0 * inf = NaN through torch.where).
    tiny = 1e-24 if dtype == torch.float64 else 1e-12
    acos_eps = 1e-7 if dtype == torch.float64 else 1e-6

    valid = valid_depth(z)
    inv_depth = torch.where(valid, 1.0 / torch.where(valid, z, torch.ones_like(z)), torch.zeros_like(z))
    z_safe = torch.where(valid, z, torch.ones_like(z))
    n = prepare_normals(normal, z, k)

    fx, fy = k[:, 0, 0].view(b, 1, 1, 1), k[:, 1, 1].view(b, 1, 1, 1)
    cx, cy = k[:, 0, 2].view(b, 1, 1, 1), k[:, 1, 2].view(b, 1, 1, 1)
    u_pix = torch.arange(w, dtype=dtype, device=device).view(1, 1, 1, w).expand(b, 1, h, w)
    v_pix = torch.arange(h, dtype=dtype, device=device).view(1, 1, h, 1).expand(b, 1, h, w)

    dir_noise, step_noise = _noise(noise, h, w, frame, device, dtype)
    reader = _DepthReader(inv_depth, z_safe * valid if depth_sampling == "bilinear" else None, depth_sampling)

    infinite = math.isinf(radius)
    if steps == "all":
        step_count = int(math.ceil(math.hypot(h, w)))
    else:
        step_count = int(steps)

    # Rows are processed in chunks of about `chunk_pixels` pixels: the depth buffer is read whole,
    # but every per-pixel temporary of the horizon search is chunk-sized, so peak memory stays
    # bounded at any resolution and any step count.
    rows_per_chunk = max(1, min(h, chunk_pixels // max(b * w, 1))) if chunk_pixels else h

    def chunk(r0: int, r1: int):
        def rows(t):
            return t[:, :, r0:r1] if t.dim() == 4 and t.shape[2] == h else t

        z = rows(z_full)
        z_safe, n, valid = rows(z_safe_full), rows(n_full), rows(valid_full)
        u_pix, v_pix = rows(u_pix_full), rows(v_pix_full)
        dir_noise, step_noise = rows(dir_noise_full), rows(step_noise_full)
        rays = pixel_rays(k, h, w, rows=(r0, r1))  # (B,3,rows,W), unit z
        point = rays * z_safe  # P (background pixels get a placeholder at z=1; masked at the end)
        view = -_safe_normalize(rays, eps=0.0)  # V, independent of depth

        # Azimuth frame around V, aligned with the normal: e_x is N made perpendicular to V
        # (blended with the screen x axis where N ~ V), e_y = e_x × V. The slice integrand has a
        # kink where |n_p| -> 0 (the slice plane perpendicular to the normal, at psi = pi/2 in
        # this frame); with nodes at (k + 1/2)/S the quadrature brackets that kink symmetrically
        # instead of sampling it, so an open surface seen at grazing angles stays within 2e-3
        # of 1 at 16 slices.
        vx = view[:, 0:1]
        screen_x = torch.cat([1.0 - vx * vx, -vx * view[:, 1:2], -vx * view[:, 2:3]], dim=1)
        n_perp = n - view * _dot(n, view)
        e_x = _safe_normalize(n_perp + 1e-3 * _safe_normalize(screen_x))
        e_y = _cross(e_x, view)
        vz = view[:, 2:3]
        del screen_x, n_perp
        normal = n
        total = torch.zeros_like(z)
        bent_sum = torch.zeros_like(normal) if bent_normals else None
        for s_idx in range(slices):
            # ---- slice geometry (Algorithm 1, lines 5-11, with psi-uniform directions)
            psi = math.pi * (s_idx + dir_noise) / slices
            tangent = torch.cos(psi) * e_x + torch.sin(psi) * e_y  # t ⟂ V, in the slice plane
            # Direction in the image plane (z = 0) that spans the same slice plane with V.
            d = tangent - (tangent[:, 2:3] / vz) * view
            d = _safe_normalize(d)
            su, sv = fx * d[:, 0:1], fy * d[:, 1:2]  # pixels per unit view length, times z
            px_per_unit = torch.sqrt(su * su + sv * sv)
            step_u, step_v = su / px_per_unit, sv / px_per_unit  # unit screen direction w
            axis = _cross(tangent, view)  # slice normal a (unit: t ⟂ V, both unit)
            n_proj = n - axis * _dot(n, axis)
            n_len = torch.sqrt(_dot(n_proj, n_proj) + tiny)
            x_g, y_g = _dot(n_proj, view), _dot(n_proj, tangent)
            gamma = torch.atan2(y_g, torch.where((x_g.abs() + y_g.abs()) > 0, x_g, torch.ones_like(x_g)))
            sin_g, cos_g = y_g / n_len, x_g / n_len
            low_pos, low_neg = -sin_g, sin_g  # tangent-plane horizon cosines: the hemisphere clamp

            # Projected radius in pixels along w: radius * |(fx d_x, fy d_y)| / z (clamped). It
            # places the steps (steps="all" instead walks every pixel to the border) and scales
            # the thickness relaxation.
            r_px = None if infinite else (radius * px_per_unit / z_safe).clamp(max=max_radius_px)
            sides = []
            for sign in (1.0, -1.0):
                du, dv = sign * step_u, sign * step_v
                low = low_pos if sign > 0 else low_neg
                horizon = low
                border = _border_distance(u_pix, v_pix, du, dv, w, h, tiny)
                if thickness > 0:
                    # The horizon relaxes per screen distance, not per sample, so the heuristic means
                    # the same at any step count: over one full search radius of samples below it,
                    # the horizon closes `thickness` of its gap to them.
                    reach_px = border if infinite else r_px
                    log_keep = math.log1p(-thickness) / reach_px.clamp_min(1.0)
                    prev_px = torch.zeros_like(z)
                for j in range(step_count):
                    # ---- sample position (Algorithm 1, lines 12-16)
                    if steps == "all":
                        dist_px = torch.full_like(z, float(j + 1))
                    else:
                        frac = ((j + step_noise) / step_count) ** step_power
                        dist_px = torch.clamp(frac * (border if infinite else r_px), min=1.0)
                    # steps="all" visits every pixel to the border: the 3-D distance test below is the
                    # radius (a point within the radius can project beyond radius*f/z when it is
                    # nearer the camera than P).
                    inside = dist_px <= border
                    us = u_pix + du * dist_px
                    vs = v_pix + dv * dist_px
                    iz_s, uq, vq, hit = reader.read(us, vs)
                    ray_q = torch.cat([(uq - cx) / fx, (vq - cy) / fy, torch.ones_like(uq)], dim=1)
                    delta = ray_q - iz_s * point  # ∝ S − P (times iz_s >= 0)
                    delta_len = torch.sqrt(_dot(delta, delta) + tiny)
                    cos_s = _dot(delta, view) / delta_len
                    if not infinite:
                        # distance falloff: full weight to radius*(1-falloff), zero at radius
                        reach_iz = radius * iz_s
                        if falloff > 0:
                            weight = ((reach_iz - delta_len) / (falloff * reach_iz).clamp_min(tiny)).clamp(0.0, 1.0)
                            if falloff_shape == "smooth":
                                weight = weight * weight * (3.0 - 2.0 * weight)
                        else:
                            weight = (delta_len <= reach_iz).to(dtype)
                        cos_s = low + weight * (cos_s - low)
                        inside = inside & (weight > 0)  # beyond the radius: no occluder, no relaxation
                    inside = inside & hit
                    cos_s = torch.where(inside, cos_s, low)
                    # ---- horizon update (line 17) with the thickness heuristic of §4.3
                    if thickness > 0:
                        blend = 1.0 - torch.exp(log_keep * (dist_px - prev_px).clamp_min(0.0))
                        prev_px = dist_px
                        relaxed = horizon + blend * (cos_s - horizon)
                        updated = torch.where(cos_s > horizon, cos_s, relaxed)
                        horizon = torch.where(inside, torch.maximum(updated, low), horizon)
                    else:
                        horizon = torch.maximum(horizon, cos_s)
                sides.append(horizon)
            c_pos, c_neg = sides
            h_pos = torch.acos(c_pos.clamp(-1 + acos_eps, 1 - acos_eps))
            h_neg = -torch.acos(c_neg.clamp(-1 + acos_eps, 1 - acos_eps))
            # ---- inner integral (lines 18-26), as occlusion = open value - visible value: the open
            # slice's value integrates to exactly 1 over the azimuth, so only the occluded part is
            # estimated by quadrature (a control variate). An unoccluded pixel is exactly 1 for any
            # slice count and any noise, and a single noisy slice is never above 1.
            # Per side: occlusion = arc(open horizon) − arc(h), exactly 0 where no sample rose above
            # the tangent plane. Open horizons: arc(γ ± π/2) = ¼(2 cos γ + (2γ ± π) sin γ).
            raised_pos, raised_neg = c_pos > low_pos, c_neg > low_neg
            if weighting == "cosine":
                open_pos = 0.25 * (2.0 * cos_g + (2.0 * gamma + math.pi) * sin_g)
                open_neg = 0.25 * (2.0 * cos_g + (2.0 * gamma - math.pi) * sin_g)
                occ_pos = open_pos - _arc_cosine(h_pos, gamma, sin_g, cos_g)
                occ_neg = open_neg - _arc_cosine(h_neg, gamma, sin_g, cos_g)
                occluded = n_len * (torch.where(raised_pos, occ_pos, 0.0) + torch.where(raised_neg, occ_neg, 0.0))
            else:
                # uniform: ½(1 − cos h) per side, so the occluded part is ½(cos h − cos h_open)
                occluded = 0.5 * (torch.where(raised_pos, c_pos - low_pos, 0.0) + torch.where(raised_neg, c_neg - low_neg, 0.0))
            total = total + occluded
            if bent_normals:
                t0, t1 = _bent_slice(h_neg, h_pos, gamma)
                bent_sum = bent_sum + n_len * (t0 * tangent + t1 * view)

        visibility = 1.0 - total / slices
        if clamp:
            visibility = visibility.clamp(0.0, 1.0)
        visibility = torch.where(valid, visibility, torch.ones_like(visibility))
        bent = None
        if bent_normals:
            bent = _safe_normalize(bent_sum)
            bent_len = _dot(bent_sum, bent_sum)
            bent = torch.where((bent_len > tiny) & valid, bent, n)
        return visibility, bent

    z_full, z_safe_full, n_full, valid_full = z, z_safe, n, valid
    u_pix_full, v_pix_full = u_pix, v_pix
    dir_noise_full, step_noise_full = dir_noise, step_noise
    parts = [chunk(r0, min(r0 + rows_per_chunk, h)) for r0 in range(0, h, rows_per_chunk)]
    visibility = torch.cat([p[0] for p in parts], dim=2) if len(parts) > 1 else parts[0][0]
    bent = None
    if bent_normals:
        bent = torch.cat([p[1] for p in parts], dim=2) if len(parts) > 1 else parts[0][1]
    return GTAOResult(visibility.to(out_dtype), None if bent is None else bent.to(out_dtype))


def _border_distance(u, v, du, dv, w: int, h: int, tiny: float) -> torch.Tensor:
    """Screen distance (pixels) from (u, v) along unit direction (du, dv) to the last texel centres."""
    # Samples stay within the texel centres [0, W-1] x [0, H-1], where reads need no clamping.
    bu = torch.where(du > 0, (w - 1 - u) / du.clamp_min(tiny), u / (-du).clamp_min(tiny))
    bv = torch.where(dv > 0, (h - 1 - v) / dv.clamp_min(tiny), v / (-dv).clamp_min(tiny))
    return torch.minimum(bu, bv)


class GTAO(nn.Module):
    """Module form of :func:`gtao`: stores the keyword arguments, ``forward`` calls the function.

    Example:
        >>> module = GTAO.preset("high")
        >>> module.slices, module.steps
        (4, 8)
    """

    def __init__(
        self,
        *,
        radius: float = 1.0,
        slices: int = 4,
        steps: Union[int, str] = 8,
        falloff: float = DEFAULTS["falloff"],
        thickness: float = DEFAULTS["thickness"],
        weighting: str = "cosine",
        noise: str = "none",
        max_radius_px: float = 256.0,
        bent_normals: bool = False,
        depth_sampling: str = DEFAULTS["depth_sampling"],
        step_power: float = DEFAULTS["step_power"],
        radius_scale: float = DEFAULTS["radius_scale"],
        falloff_shape: str = "linear",
    ) -> None:
        super().__init__()
        _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                          radius_scale, falloff_shape)
        self.radius, self.slices, self.steps = radius, slices, steps
        self.falloff, self.thickness, self.weighting, self.noise = falloff, thickness, weighting, noise
        self.max_radius_px, self.bent_normals = max_radius_px, bent_normals
        self.depth_sampling, self.step_power = depth_sampling, step_power
        self.radius_scale, self.falloff_shape = radius_scale, falloff_shape

    def options(self) -> dict:
        return dict(
            radius=self.radius, slices=self.slices, steps=self.steps, falloff=self.falloff, thickness=self.thickness,
            weighting=self.weighting, noise=self.noise, max_radius_px=self.max_radius_px,
            bent_normals=self.bent_normals, depth_sampling=self.depth_sampling, step_power=self.step_power,
            radius_scale=self.radius_scale, falloff_shape=self.falloff_shape,
        )

    @classmethod
    def preset(cls, name: str, **overrides) -> "GTAO":
        """A module with a named preset (:data:`PRESETS`), optionally overriding options."""
        if name not in PRESETS:
            raise InputError(f"preset: unknown name {name!r}; expected one of {tuple(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def forward(self, depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor, frame=0) -> GTAOResult:
        return gtao(depth, normal, intrinsics, frame=frame, **self.options())

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options().items())
