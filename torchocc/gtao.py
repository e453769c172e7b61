"""GTAO: cosine-weighted horizon-based ambient occlusion (Jimenez et al. 2016, §3-§4).

The public entry points: :func:`gtao` and its module form :class:`GTAO`. The estimator itself, one
horizon scan per pixel, slice and side written as plain tensor functions in the order of the
paper's Algorithm 1, lives in :mod:`torchocc._scan`; docs/gtao.md derives each step. Notation:
``P`` the pixel's view-space point, ``V = -P/|P|``, ``N`` the normal, a slice is the plane that
holds ``V`` and a screen direction; ``t`` is the slice's in-plane tangent (perpendicular to ``V``),
``n_p`` the normal projected into the slice, ``gamma`` its signed angle from ``V``.

Where torchocc departs from the engines (each is measured, see the README):

* **Azimuth sampling.** Slices are spaced uniformly in the azimuth ``psi`` around ``V`` and the
  screen direction is derived from the slice plane, instead of spacing them uniformly in screen
  angle: screen-uniform slices are not uniform in ``psi`` off-axis, which biases engines by ~1%
  at 60 degrees and more at wide fov; uniform ``psi`` makes every slice weigh the same and an
  unoccluded pixel exactly 1 at any pixel of any field of view, also with one noisy slice.
* **Horizon cosines from homogeneous points.** A sample at screen position ``q`` with inverse
  depth ``iz`` gives ``S - P ∝ r_q - iz P`` (``r_q`` the pixel ray with unit z), so background
  samples (``iz = 0``) are points at infinity and need no special case.
* **Depth reads.** ``depth_sampling`` picks nearest texel, bilinear in z, bilinear in ``1/z``
  (the raw default), or ``"plane"`` (the ``high`` and ``ultra`` presets'): the nearest texel's
  ``1/z`` continued along its screen gradient. A plane's ``1/z`` is affine in screen space, so both
  of the last reconstruct planes exactly between texel centres; a plane read is never a blend of
  two surfaces across a depth edge (docs/gtao.md, "Plane reads").
* **Two occlusion models.** ``occlusion="horizon"`` is the paper's (everything behind the depth
  buffer is solid); ``occlusion="bitmask"`` treats each sample as a slab of ``object_thickness``
  or reaching to a second depth layer (``back_depth``), with sectors of equal cosine-weighted
  measure so that counting them is exact up to the sector quantisation (docs/bitmask.md).

Speed and memory: by default (``backend="auto"``) the scan runs as one compiled per-pixel kernel
(:mod:`torchocc._kernel`, Dr.Jit: SIMD lanes and threads on the CPU, or CUDA; docs/kernel.md)
that keeps each pixel's running state in registers. The torch path, the reference and the
differentiable one, processes the image in chunks of rows and every chunk in blocks of about
``chunk_samples`` samples, so its peak memory is bounded at any resolution and step count;
``compile=True`` runs its chunks through ``torch.compile``, which fuses the reads and the
arithmetic of a pass into one loop.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Optional, Union

import torch
import torch.nn as nn

from . import _kernel, _kernel_frame
from ._checks import (
    InputError,
    _is_compiling,
    check_depth_values,
    check_frame,
    check_frame_shapes,
    check_same,
    check_shape,
    check_tensor,
    compute_dtype,
)
from ._compile import chunk_runner
from ._scan import ScanOptions, border_slopes, build_texture, sector_directions
from ._transfer import transfer_rows
from .camera import batch_intrinsics, channel_norm, prepare_normals, valid_depth, view_vectors
from .options import (  # noqa: F401  (re-exported: the option values are part of this module's API)
    CHUNK_SAMPLES,
    DEPTH_SAMPLING,
    FALLOFF_SHAPES,
    GTAO_OPTIONS,
    MAX_SECTORS,
    NOISE,
    OCCLUSION,
    PRESETS,
    THICKNESS_PER_RADIUS,
    TRANSFER_ORDER,
    WEIGHTING,
    check_gtao_options,
    defaults,
    option_docs,
)
from .resample import tile_filter_parts
from .sh import coefficient_count
from .thickness import extent_thickness, face_thickness

__all__ = ["GTAOResult", "SliceVisibility", "gtao", "GTAO", "PRESETS", "paper_noise", "r2_noise", "DEPTH_SAMPLING", "NOISE", "WEIGHTING", "OCCLUSION"]

# Paper §5 and its slides (as HDRP reads them):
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
        slices: the :class:`SliceVisibility` (``return_slices=True``), else ``None``.
        transfer: ``(B,9,H,W)`` view-space SH transfer vector (``transfer="sh2"``; ``(B,16,H,W)``
            for ``"sh3"``; 0 at background pixels), else ``None``.
    """

    visibility: torch.Tensor
    bent_normal: Optional[torch.Tensor] = None
    slices: Optional["SliceVisibility"] = None
    transfer: Optional[torch.Tensor] = None


@dataclass(frozen=True)
class SliceVisibility:
    """Each slice's visibility, per pixel (``gtao(..., return_slices=True)``; docs/gtso.md,
    "Specular occlusion from the slices").

    A slice ``s`` is the plane through the view vector ``V`` and the tangent ``t_s``, ``t_0``
    rotated about ``V`` by ``s π / S`` (toward ``t_0 × V``). Its half ``j`` (``j < S``: the + side,
    along ``t_j``; ``j >= S``: the − side of slice ``j − S``) lies at azimuth ``j π / S`` from
    ``t_0``. A direction of a half slice is placed by its cumulative measure ``u`` in [0,1] from
    ``V`` (0) to the pixel's tangent plane (1), the cosine-weighted solid angle of the directions
    between (``weighting="uniform"``: the solid angle); it is visible where ``u`` is below the
    horizon's and its sector (bitmask) is free.

    Attributes:
        tangent: ``(B,3,H,W)`` ``t_0``, unit, perpendicular to ``V`` (view space).
        horizon: ``(B,2S,H,W)`` the horizon's ``u`` per half slice (1 where nothing rose).
        sectors: ``(B,2S,H,W)`` int64, bit ``k`` set where sector ``k`` (``u`` in ``[k/N, (k+1)/N)``,
            ``N = sector_count``) is occupied; ``None`` for the horizon model.
        sector_count, weighting: the bitmask's ``sectors`` (0 for the horizon model) and the
            estimator's ``weighting``.
        filter_shift: the 4x4 window placement (0/1, int or ``(B,)``) where the estimator ran its
            spatial filter (``spatial_filter=True``): ``gtso(method="bitmask")`` then averages its
            result over the same window, so that it matches the filtered AO; ``None`` otherwise.
        incidence_horizon, incidence_sectors: ``(B,2,H,W)`` the same for one more slice per pixel,
            in the plane of ``V`` and the normal (``incidence_slice=True``): half 0 toward the
            normal's side, which holds the mirror direction, half 1 away; ``None`` without it.
    """

    tangent: torch.Tensor
    horizon: torch.Tensor
    sectors: Optional[torch.Tensor] = None
    sector_count: int = 0
    weighting: str = "cosine"
    filter_shift: Optional[Union[int, torch.Tensor]] = None
    incidence_horizon: Optional[torch.Tensor] = None
    incidence_sectors: Optional[torch.Tensor] = None


# The defaults (torchocc/options.py) were chosen by minimising the mean MAE against the Embree mesh
# ground truth over the procedural scenes at radii 0.5 and 1.0 (coordinate search, as XeGTAO
# auto-tuned; the test meshes held out): `python scripts/gtao_vs_raytraced.py`,
# docs/results/gtao_vs_raytraced.md. A short linear falloff (the last 20% of the radius) with a
# search radius 1.2x the AO radius, evenly spaced steps (power 1 edged out XeGTAO's quadratic
# spacing; the rotated presets space theirs by a power of 1.5, options.py says why) and no thickness
# heuristic (its step-invariant form did not lower the mean error).
_D = defaults(GTAO_OPTIONS)

# PRESETS: the named option sets, declared with the options (torchocc/options.py)

def _noise_tile(height: int, width: int, device, dtype):
    """The paper's 4x4 spatial tile (slides; HDRP's reading with ``y & 3``), each ``(1,1,H,W)``:
    direction ``(4*((x+y)&3) + (y&3))/16`` (16 distinct values per tile) and step offset
    ``0.25*((y-x)&3)``."""
    x = torch.arange(width, device=device).view(1, 1, 1, width)
    y = torch.arange(height, device=device).view(1, 1, height, 1)
    return (4 * ((x + y) & 3) + (y & 3)).to(dtype) / 16.0, 0.25 * ((y - x) & 3).to(dtype)


def paper_noise(height: int, width: int, frame, device=None, dtype=torch.float32):
    """The paper's spatio-temporal noise: ``(direction, offset)`` in [0,1), each ``(B|1,1,H,W)``.

    Spatial 4x4 tile (slides; HDRP's reading with ``y & 3``): direction
    ``(4*((x+y)&3) + (y&3))/16``, step offset ``0.25*((y-x)&3)``. Temporal: the direction is
    rotated by ``{60,300,180,240,120,0}/360`` turns (``frame % 6``) and the offset shifted by
    ``{0,0.5,0.25,0.75}`` (``(frame // 6) % 4``): a 24-frame cycle.
    """
    spatial_dir, spatial_off = _noise_tile(height, width, device, dtype)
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
    spatial_dir, spatial_off = _noise_tile(height, width, device, dtype)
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


def gtao(depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor, *, frame: Union[int, torch.Tensor] = 0,
         back_depth: Optional[torch.Tensor] = None, **options) -> GTAOResult:
    """Ground-truth ambient occlusion from a depth buffer and normals.

    Args:
        depth: ``(B,1,H,W)`` view-space z; 0 or +inf = background (visibility 1).
        normal: ``(B,3,H,W)`` view-space normals (normalised; back-facing ones flipped;
            zero-length ones rebuilt from depth).
        intrinsics: ``(B,3,3)`` or ``(3,3)``.
        frame: frame index for temporal noise (int or ``(B,)`` tensor).
        back_depth: bitmask only: optional ``(B,1,H,W)`` view z of the second surface along each
            pixel ray (a closed object's back face); 0 or +inf where there is none (there,
            ``object_thickness`` applies).
{options}

    Returns:
        :class:`GTAOResult` with ``visibility (B,1,H,W)``, optionally ``bent_normal (B,3,H,W)`` and
        ``slices`` (:class:`SliceVisibility`), in the input dtype (half inputs are computed in float32).

    Shape:
        depth ``(B,1,H,W)``, normal ``(B,3,H,W)``, intrinsics ``(B,3,3)`` or ``(3,3)``,
        back_depth ``(B,1,H,W)``.

    Example:
        >>> import torch, torchocc
        >>> depth = torch.full((1, 1, 8, 8), 2.0)
        >>> normal = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, 8, 8)
        >>> K = torchocc.camera.intrinsics_from_fov(1.0, 8, 8)
        >>> torchocc.gtao(depth, normal, K).visibility.shape
        torch.Size([1, 1, 8, 8])
        >>> round(float(torchocc.gtao(depth, normal, K, occlusion="bitmask").visibility.min()), 6)  # an open plane
        1.0
    """
    o = resolve_options(options, "", "gtao: ")
    sizes = check_frame_shapes(depth, normal)
    k = batch_intrinsics(intrinsics, sizes["B"])
    compiled = bool(o["compile"]) and not _is_compiling()
    kernel = _kernel.use_kernel(o["backend"], compiled, depth, normal, intrinsics, back_depth)
    # where the kernel runs, the frame's checks and normals run in kernels too (docs/kernel.md, "The
    # frame's checks and normals"); they hand back to the tensor ops wherever those must decide
    check_frame(depth, normal, k, prechecked=_kernel_frame.frame_check if kernel else None)
    _check_back_depth(back_depth, depth, sizes, o["occlusion"])
    out_dtype, work = depth.dtype, compute_dtype(depth.dtype)
    b, _, h, w = depth.shape
    k = k.to(device=depth.device, dtype=work)
    opts = _scan_options(o, h, w)
    z = depth.to(work)
    # the normals first: their temporaries are gone before the textures exist (peak memory;
    # docs/kernel.md, "Memory"); in the kernel with the surface mask, which it computes on the way
    prepared = _kernel_frame.unit_normals(normal.to(work), z, k, with_valid=True) if kernel else None
    n, valid = prepared if prepared is not None else (prepare_normals(normal.to(work), z, k), valid_depth(z))
    # Finite slabs also read the surface texture (1/z and its gradient at the nearest texel), to drop
    # reads that blend across depth edges and to join samples of one surface (an infinitely thick
    # scene is the heightfield, where such reads are part of the surface).
    finite_slabs = o["occlusion"] == "bitmask" and (back_depth is not None or math.isfinite(opts.object_thickness))
    # (plane reads are the surface texture's, for either model)
    surface = (finite_slabs and o["depth_sampling"] != "nearest") or o["depth_sampling"] == "plane"
    # the thickness of each object's visible width (torchocc/thickness.py), where the slabs are
    # finite: a fourth plane of the surface texture, read with it (no second layer's reads; with
    # nearest reads, which have no surface texture, the second layer it gives)
    # (thickness_model="faces" bounds that width by the faces around each pixel)
    extent = o["occlusion"] == "bitmask" and o["thickness_model"] in ("extent", "faces") and math.isfinite(opts.object_thickness)
    faces = extent and o["thickness_model"] == "faces"

    slope = float(o["silhouette_slope"])

    def fill(plane=None):  # the estimate, into ``plane`` where one is given
        if faces:
            return face_thickness(z, valid, k, n, opts.object_thickness, out=plane, slope=slope)
        return extent_thickness(z, valid, k, opts.object_thickness, out=plane)

    texels = None
    if kernel and surface:  # the surface texture by Dr.Jit kernels too (docs/kernel.md, "The surface texture")
        from ._kernel_texture import surface_texels
        texels = surface_texels(z, valid, k, opts.object_thickness if extent else None, normal=n if faces else None,
                                slope=slope, packed=_kernel.packs(o["occlusion"], o["depth_sampling"], work))
    texture = build_texture(z, valid, o["depth_sampling"], surface=surface, thickness=fill if extent and surface else None,
                            for_kernel=kernel, texels=texels, off_screen=opts.off_screen)
    if opts.off_screen == "extend" and not surface:  # (with a surface texture, its gradients continue the border)
        texture = texture._replace(border=border_slopes(z, valid))
    back = None
    zb = None if back_depth is None else back_depth.to(work)
    if zb is None and extent and not surface:  # the estimate as a second layer (0 without a surface)
        zb = torch.where(valid, z + fill(), torch.zeros_like(z))
    if zb is not None:
        back = build_texture(zb, valid_depth(zb) & valid & (zb > z), o["depth_sampling"],  # behind the first only
                             off_screen=opts.off_screen)
    # the kernel takes the depth as it is, with the mask (no full-size copy)
    z_safe = z if kernel else torch.where(valid, z, torch.ones_like(z))
    # the noise repeats every 4 pixels: the kernel reads one 4x4 tile (no two full-size planes)
    dir_noise, step_noise = _noise(o["noise"], min(h, 4) if kernel else h, min(w, 4) if kernel else w, frame,
                                   depth.device, work)
    # the torch path's bent-normal table (the kernel builds its own, with the boundaries' angles)
    directions = sector_directions(o["sectors"], o["weighting"], work, depth.device) \
        if o["occlusion"] == "bitmask" and o["bent_normals"] and not kernel else None
    if kernel and o["transfer"] != "none":  # the kernel integrates the transfer in the same pass
        opts = dataclasses.replace(opts, transfer=TRANSFER_ORDER[o["transfer"]], slices_out=bool(o["return_slices"]))
    scan = (texture, back, z_safe, n, valid, k, dir_noise, step_noise)
    parts = _scan_image(*scan, opts, directions, o["chunk_samples"], compiled, kernel)
    visibility = _cat_rows_of(parts, "visibility", work)
    bent = _cat_rows_of(parts, "bent_normal", work) if o["bent_normals"] else None
    record = _slice_visibility(parts, scan, opts, o, frame, compiled, kernel, work) if opts.slices_out else None
    transfer = None
    if opts.transfer:
        transfer = _cat_rows_of(parts, "transfer", work)
    elif o["transfer"] != "none":  # the torch path: from the slice record
        transfer = _transfer_image(record, n, k, valid, order=TRANSFER_ORDER[o["transfer"]])
    del scan, texture, back, parts, texels  # (freed before the filter's temporaries exist)
    if kernel and surface:  # the texels are Dr.Jit's memory, which it keeps pooled once freed: hand it back
        _kernel._drjit().flush_malloc_cache()
    if o["spatial_filter"]:
        visibility, bent, transfer = _spatial_filter(visibility, bent, z, n, frame, bool(o["clamp"]), transfer,
                                                     "kernel" if kernel else "torch")
    if record is not None and o["return_slices"]:
        record = _record_in(record, out_dtype)
    else:
        record = None
    return GTAOResult(visibility.to(out_dtype), None if bent is None else bent.to(out_dtype), record,
                      None if transfer is None else transfer.to(out_dtype))


def _record_in(record: "SliceVisibility", dtype) -> "SliceVisibility":
    """The slice record with its float fields in ``dtype``."""
    def cast(x):
        return x if x is None or x.dtype == torch.int64 else x.to(dtype)
    return dataclasses.replace(record, tangent=cast(record.tangent), horizon=cast(record.horizon),
                               incidence_horizon=cast(record.incidence_horizon))


def _transfer_image(record: "SliceVisibility", n: torch.Tensor, k: torch.Tensor, valid: torch.Tensor,
                    chunk: int = 1 << 16, order: int = 2) -> torch.Tensor:
    """``(B,9,H,W)`` (``order`` 3: ``(B,16,H,W)``): the SH transfer of every surface pixel from its
    slices (torchocc/_transfer.py)."""
    count = coefficient_count(order)
    if order != 2:  # band 3 samples the integrand per half slice: (halves, 12, 16) temporaries
        chunk = max(1, chunk // 8)
    b, _, h, w = n.shape
    view = view_vectors(k, h, w)
    mask = valid[:, 0]

    def rows(x):
        return x.permute(0, 2, 3, 1)[mask]

    tangent, horizon, nr, vr = rows(record.tangent), rows(record.horizon), rows(n), rows(view)
    sectors = rows(record.sectors) if record.sectors is not None else None
    out = torch.zeros(b, h, w, count, device=n.device, dtype=n.dtype)
    values = torch.empty(nr.shape[0], count, device=n.device, dtype=n.dtype)
    for p0 in range(0, nr.shape[0], chunk):
        p1 = min(p0 + chunk, nr.shape[0])
        values[p0:p1] = transfer_rows(tangent[p0:p1], horizon[p0:p1], None if sectors is None else sectors[p0:p1],
                                      record.sector_count, record.weighting, nr[p0:p1], vr[p0:p1], order=order)
    out[mask] = values
    return out.permute(0, 3, 1, 2)


def resolve_options(options: dict, where: str, caller: str | None = None) -> dict:
    """Every option of the table (torchocc/options.py), the given ones checked and the rest at
    their defaults; an unknown name is an :class:`~torchocc.InputError` with a "did you mean".
    ``where`` prefixes a bad value's message, ``caller`` (default: ``where``) an unknown name's."""
    unknown = [key for key in options if key not in GTAO_OPTIONS]
    if unknown:
        hint = difflib.get_close_matches(unknown[0], list(GTAO_OPTIONS), n=1)
        raise InputError(f"{where if caller is None else caller}unknown option {unknown[0]!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                         + f"; the options are {', '.join(GTAO_OPTIONS)}")
    full = {name: options.get(name, default) for name, default in _D.items()}
    check_gtao_options(full, where=where)
    return full


def _check_back_depth(back_depth, depth, sizes: dict, occlusion: str) -> None:
    if back_depth is None:
        return
    if occlusion != "bitmask":
        raise InputError("back_depth: a second depth layer is used by occlusion='bitmask' only")
    check_tensor(back_depth, "back_depth")
    check_same(sizes, check_shape(back_depth, ["B", "1", "H", "W"], "back_depth"), "back_depth", "depth")
    if back_depth.device != depth.device:
        raise InputError(f"back_depth: on device {back_depth.device}, but depth is on {depth.device}")
    check_depth_values(back_depth, "back_depth")


def _scan_options(o: dict, h: int, w: int) -> ScanOptions:
    """The scan's options from the estimator's (the bitmask's default thickness a fraction of the radius)."""
    thickness = o["object_thickness"]
    if thickness is None:
        thickness = THICKNESS_PER_RADIUS * float(o["radius"]) if math.isfinite(o["radius"]) else math.inf
    steps = o["steps"]
    return ScanOptions(
        slices=o["slices"], step_count=int(math.ceil(math.hypot(h, w))) if steps == "all" else int(steps),
        all_steps=steps == "all", radius=float(o["radius"]) * float(o["radius_scale"]), falloff=float(o["falloff"]),
        falloff_shape=o["falloff_shape"], thickness=float(o["thickness"]), weighting=o["weighting"],
        max_radius_px=float(o["max_radius_px"]), depth_sampling=o["depth_sampling"], step_power=float(o["step_power"]),
        occlusion=o["occlusion"], object_thickness=float(thickness), sectors=int(o["sectors"]),
        bent_normals=bool(o["bent_normals"]), clamp=bool(o["clamp"]) and not o["spatial_filter"],
        flat_reads=bool(o["compile"]) or _is_compiling(), slices_out=bool(o["return_slices"]) or o["transfer"] != "none",
        # (an unbounded search ends at the border: nothing beyond it is within its reach)
        off_screen=o["off_screen"] if math.isfinite(float(o["radius"])) else "empty",
    )


def _slice_visibility(parts: list, scan: tuple, opts: ScanOptions, o: dict, frame, compiled: bool, kernel: bool, out_dtype):
    """The :class:`SliceVisibility` of the chunks' slice records, with the incidence slice where asked."""
    fields = [_cat_rows_of(parts, name, out_dtype) for name in ("tangent", "horizon", "sectors")]
    valid = scan[4]

    def unoccluded_off_surfaces(horizon, sectors):
        """The record of the pixels off the surfaces: unoccluded, as the kernel writes it (it marches
        no steps there); the torch path's record is made so."""
        if kernel:
            return horizon, sectors
        horizon = torch.where(valid, horizon, torch.ones_like(horizon))
        return horizon, None if sectors is None else torch.where(valid, sectors, torch.zeros_like(sectors))

    fields[1], fields[2] = unoccluded_off_surfaces(fields[1], fields[2])
    incidence = [None, None]
    if o["incidence_slice"] and o["return_slices"]:
        # one more slice per pixel, in the plane of V and N (slice azimuth 0: the mirror direction R
        # lies in it), for the specular occlusion only (docs/gtso.md)
        steps = o["incidence_steps"]
        plane_steps = opts.step_count if opts.all_steps or steps is None else int(steps)
        plane = dataclasses.replace(opts, slices=1, bent_normals=False, step_count=plane_steps, transfer=False)
        texture, back, z, n, valid, k, dir_noise, step_noise = scan
        extra = _scan_image(texture, back, z, n, valid, k, torch.zeros_like(dir_noise[:, :1, :1, :1]), step_noise, plane,
                            None, o["chunk_samples"], compiled, kernel)
        incidence = list(unoccluded_off_surfaces(_cat_rows_of(extra, "horizon", out_dtype), _cat_rows_of(extra, "sectors", out_dtype)))
    return SliceVisibility(*fields, sector_count=int(o["sectors"]) if o["occlusion"] == "bitmask" else 0,
                           weighting=o["weighting"],
                           filter_shift=_filter_shift(frame, fields[1].device) if o["spatial_filter"] else None,
                           incidence_horizon=incidence[0], incidence_sectors=incidence[1])


# gtao's signature is the table's: depth, normal, intrinsics, then every option keyword-only with its
# default (introspection, help(), the test that pins it), then the per-frame inputs
gtao.__signature__ = inspect.Signature(
    [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD) for name in ("depth", "normal", "intrinsics")]
    + [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option.default) for name, option in GTAO_OPTIONS.items()]
    + [inspect.Parameter("frame", inspect.Parameter.KEYWORD_ONLY, default=0),
       inspect.Parameter("back_depth", inspect.Parameter.KEYWORD_ONLY, default=None)],
    return_annotation=GTAOResult)


if gtao.__doc__:  # the options' docs come from their one declaration (torchocc/options.py)
    gtao.__doc__ = gtao.__doc__.replace("{options}", option_docs(GTAO_OPTIONS))


def _spatial_filter(visibility, bent, z, n, frame, clamp: bool, transfer=None, backend: str = "torch"):
    """The 4x4 edge-aware average of the unclamped estimate (and the bent normal, renormalised;
    the shading normal where the average cancels out; and the SH transfer), clamped after averaging
    so that it stays unbiased. The window alternates every other frame, per batch element."""
    parts = [x for x in (visibility, bent, transfer) if x is not None]
    parts = tile_filter_parts(parts, z, n, size=4, shift=_filter_shift(frame, z.device), backend=backend,
                              clamp_first=clamp)
    visibility = parts[0]
    if bent is not None:
        length = channel_norm(parts[1])
        bent = torch.where(length > 0.5, parts[1] / length.clamp_min(1e-12), n)
    if transfer is not None:
        transfer = parts[-1]
    return visibility, bent, transfer


def _scan_image(texture, back, z, n, valid, k, dir_noise, step_noise, opts: ScanOptions, directions, chunk_samples: int,
                compiled: bool, kernel: bool = False) -> list:
    """Every chunk of rows through :func:`run_chunk` (or its compiled form), or the whole image
    through the kernel: their outputs."""
    if kernel:
        return [_kernel.scan_image(texture, back, z, n, valid, k, dir_noise, step_noise, opts)]
    run = chunk_runner(opts, compiled)
    b, _, h, w = z.shape
    # Every per-sample temporary holds one step of a block of rows (about `chunk_samples` / 8 pixel-
    # slice sides: a few of them fit in the L2 cache), so the peak memory is bounded at any
    # resolution and step count; the slice geometry is set up for chunks of 8 such blocks (fewer,
    # larger tensor ops). Compiled, the scan of a chunk is one loop with no per-sample temporaries.
    per_row = b * w * 2 * opts.slices
    if opts.flat_reads:
        rows = h if chunk_samples <= 0 else max(1, min(h, chunk_samples // per_row))
        block_rows = None
    else:
        block_rows = h if chunk_samples <= 0 else max(1, min(h, chunk_samples // (8 * per_row)))
        rows = min(h, 8 * block_rows)
    parts = []
    for r0 in range(0, h, rows):
        r1 = min(r0 + rows, h)
        parts.append(run(texture, back, z[:, :, r0:r1], n[:, :, r0:r1], valid[:, :, r0:r1], k,
                         _rows(dir_noise, r0, r1, h), _rows(step_noise, r0, r1, h), r0, h, block_rows, opts, directions))
    return parts


def _cat_rows_of(parts: list, name: str, dtype):
    """Field ``name`` of every chunk's :class:`~torchocc._scan.ChunkOutput`, concatenated along the
    rows (floats in ``dtype``)."""
    items = [getattr(p, name) for p in parts]
    if items[0] is None:
        return None
    field = torch.cat(items, dim=2) if len(items) > 1 else items[0]
    return field if field.dtype == torch.int64 else field.to(dtype)


def _filter_shift(frame, device):
    """The 4x4 window's placement: it alternates every other frame, per batch element."""
    return frame % 2 if isinstance(frame, int) else torch.as_tensor(frame, device=device).reshape(-1) % 2


def _rows(t: torch.Tensor, r0: int, r1: int, h: int) -> torch.Tensor:
    return t[:, :, r0:r1] if t.shape[2] == h else t


class GTAO(nn.Module):
    """Module form of :func:`gtao`: stores the keyword arguments, ``forward`` calls the function.

    ``compile=True`` runs the estimator's chunks through ``torch.compile`` (see :func:`gtao`);
    ``torch.compile(module)`` of the whole module works too.

    Example:
        >>> module = GTAO.preset("high")
        >>> module.slices, module.steps
        (2, 16)
        >>> GTAO.preset("high", occlusion="bitmask").occlusion
        'bitmask'
    """

    def __init__(self, **options) -> None:
        super().__init__()
        # one read-only mapping of every option, defaults filled in from the table
        self._options = MappingProxyType(resolve_options(options, "GTAO: "))

    def options(self) -> dict:
        """The keyword arguments passed to :func:`gtao`."""
        return dict(self._options)

    @classmethod
    def preset(cls, name: str, **overrides) -> "GTAO":
        """A module with a named preset (:data:`PRESETS`), optionally overriding options."""
        if name not in PRESETS:
            raise InputError(f"preset: unknown name {name!r}; expected one of {tuple(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def forward(self, depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor, frame=0,
                back_depth: Optional[torch.Tensor] = None) -> GTAOResult:
        return gtao(depth, normal, intrinsics, frame=frame, back_depth=back_depth, **self._options)

    def extra_repr(self) -> str:
        shown = ("radius", "slices", "steps")  # and whatever differs from its default
        return ", ".join(f"{k}={v!r}" for k, v in self._options.items() if k in shown or v != _D[k])


# GTAO's signature is the table's: keyword-only options with their defaults (introspection, help()),
# and each option readable as an attribute (module.slices) unless nn.Module has that name (compile).
GTAO.__init__.__signature__ = inspect.Signature(
    [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    + [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option.default) for name, option in GTAO_OPTIONS.items()])
for _name in GTAO_OPTIONS:
    if not hasattr(nn.Module, _name):
        setattr(GTAO, _name, property(lambda self, _n=_name: self._options[_n], doc=GTAO_OPTIONS[_name].doc))
del _name
