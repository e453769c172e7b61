"""The bitmask's surface texture built by Dr.Jit kernels (docs/kernel.md, "The surface texture").

:func:`surface_texels` computes what :func:`torchocc._scan.build_texture` writes into its surface
planes for the scan kernel (``for_kernel=True``): per texel of the framed ``(B, H+2, W+2, 4)``
buffer, ``1/z``, its screen gradient along ``u`` and ``v`` (:func:`torchocc._scan._surface_gradient`)
and, with a thickness cap, each object's thickness from its visible extent
(:func:`torchocc.thickness.extent_thickness`). The tensor ops stay the reference and the path for
inputs that require grad; tests/test_kernel.py holds the two equal.

Five kernels. One lane per image row marches along it forward, recording where each pixel's run of
one surface starts (the cut test of :func:`torchocc.thickness._cuts`), then backward, where each
run's end is known, recording each pixel's run width; one lane per image column does the same down
the columns; then one lane per pixel reads its neighbours for the gradient and its two widths for
the thickness, and writes its texel. The marches are sequential within a lane, as the tensor path's
prefix maxima are.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch

from ._kernel import _backend, _camera, _flat, _run
from .options import SILHOUETTE_SLOPE
from .thickness import CREASE_COSINE, EDGE_TOLERANCE

__all__ = ["surface_texels"]


def surface_texels(z: torch.Tensor, valid: torch.Tensor, k: torch.Tensor, thickness_cap: Optional[float],
                   normal: Optional[torch.Tensor] = None, crease: float = CREASE_COSINE,
                   slope: float = SILHOUETTE_SLOPE, packed: bool = False) -> torch.Tensor:
    """``(B, H+2, W+2, 4)``: the framed surface texels of depth ``z (B,1,H,W)`` with surface mask
    ``valid``: ``1/z``, ``d/du``, ``d/dv`` and the thickness (``thickness_cap`` not ``None``: the
    extent estimate capped there, or with ``normal`` (``(B,3,H,W)``, unit, facing the camera) the
    faces' estimate, :func:`torchocc.thickness.face_thickness` with ``crease`` and ``slope``; else
    0), all 0 in the frame and where ``valid`` is false. ``k (B,3,3)``.
    ``packed`` (float32, no thickness): ``(B, H+2, W+2, 2)`` instead, ``1/z`` and in the second
    float's bits the gradient relative to ``1/z`` as two IEEE halves, u in the low 16 bits (the
    horizon model's plane reads: torchocc._kernel.packs, docs/kernel.md, "Packed texels")."""
    dr, tp = _backend(z.device, z.dtype)
    F, U, B = tp.F, tp.U, tp.B
    b, _, h, w = z.shape
    zf, vf = _flat(z, F), _flat(valid, B)
    kf = _camera(k, b, z, F)
    n_pix = b * h * w
    hw, wo, ho = dr.opaque(U, h * w), dr.opaque(U, w), dr.opaque(U, h)

    def fresh(tp_):
        a = dr.zeros(tp_, n_pix)
        dr.make_opaque(a)
        return a

    extent = thickness_cap is not None
    cap = None if thickness_cap is None or not math.isfinite(thickness_cap) else dr.opaque(F, float(thickness_cap))
    thick = None
    if extent:
        normals = None if normal is None else _flat(normal.to(z.dtype), F)  # the faces' bounds read the normals

        def march(rows, row_width=None):
            """One direction's two marches; the line's bound per pixel, or down the columns (given the
            rows' bounds) each pixel's thickness. (Forward and backward are two kernels: the backward
            march reads what the forward one wrote. The run starts, and with the faces the bounds
            toward the first ends, live for one direction only: peak memory.)"""
            line = _Line(dr, tp, zf, vf, hw, w if rows else h, h if rows else w, b * (h if rows else w), rows)
            first, width = fresh(U), fresh(F)
            finish = None if row_width is None else (row_width, cap)
            if normals is None:
                _run(dr, lambda: _march_forward(dr, tp, line, first), [first])
                _run(dr, lambda: _march_backward(dr, tp, line, kf, first, width, finish), [width])
            else:
                faces = _Faces(normals, fresh(F), float(crease), float(slope))
                _run(dr, lambda: _faces_forward(dr, tp, line, kf, faces, first), [first, faces.ahead])
                _run(dr, lambda: _faces_backward(dr, tp, line, kf, faces, first, width, finish), [width])
            return width

        thick = march(False, row_width=march(True))
        # the marches' arrays are gone, but Dr.Jit keeps freed memory for reuse: hand it back before
        # the texels are allocated, or the build's peak would hold both (docs/kernel.md, "Memory")
        dr.flush_malloc_cache()
    if packed:
        if extent or z.dtype != torch.float32:
            raise ValueError("packed texels hold no thickness, in float32 only")
        # every texel inside the frame is written by the kernel: only the frame is zeroed here (a
        # zero fill of the whole buffer took longer than the kernel's writes, which fault its pages
        # in on both threads)
        buffer = torch.empty(b, h + 2, w + 2, 2, dtype=z.dtype, device=z.device)
        buffer[:, 0], buffer[:, -1], buffer[:, :, 0], buffer[:, :, -1] = 0.0, 0.0, 0.0, 0.0
        if z.device.type == "cuda":  # torch zeroed the frame on its stream; Dr.Jit runs on its own
            torch.cuda.current_stream(z.device).synchronize()
        # two views of one buffer: 1/z through the floats, the halves through its 16-bit units
        out = (F(buffer.reshape(-1)), tp.F16(buffer.view(torch.float16).reshape(-1)))
        _run(dr, lambda: _texel_pass(dr, tp, zf, vf, out, thick, wo, ho, hw, n_pix), list(out))
        return buffer
    out = dr.zeros(F, b * (h + 2) * (w + 2) * 4)
    dr.make_opaque(out)
    _run(dr, lambda: _texel_pass(dr, tp, zf, vf, out, thick, wo, ho, hw, n_pix), [out])
    result = out.torch() if z.device.type == "cpu" else out.torch().to(z.device)
    return result.reshape(b, h + 2, w + 2, 4)


def _inverse(dr, tp, zf, vf, index, active=True):
    """``1/z`` at ``index`` where it holds a surface, else 0 (thickness.extent_thickness's ``block``),
    and whether it does."""
    F = tp.F
    ok = dr.gather(tp.B, vf, index, active) & active
    zj = dr.select(ok, dr.gather(F, zf, index, ok), F(1.0))
    return dr.select(ok, 1.0 / zj, F(0.0)), ok


def _cut(dr, tp, p, ok_p, a, ok_a, bb, ok_b, q, ok_q):
    """thickness._cuts for the pair ``a, bb`` (``1/z`` and surface flags) of a line, with ``p`` the
    pixel before ``a`` and ``q`` the one after ``bb`` (their flags false where they lie beyond the
    line): whether the two lie on different surfaces, or either has none."""
    F = tp.F
    both = ok_a & ok_b
    d = bb - a
    left = dr.select(ok_p & ok_a, a - p, F(0.0))
    right = dr.select(ok_b & ok_q, q - bb, F(0.0))
    miss = dr.minimum(dr.abs(d - left), dr.abs(d - right))
    return ~both | (miss > EDGE_TOLERANCE * dr.maximum(a, bb))


class _Line:
    """One lane per image row (``rows``) or column: the lane's line and how to read ``1/z`` along it."""

    def __init__(self, dr, tp, zf, vf, hw, count: int, lines_per_image: int, n_lanes, rows: bool):
        U = tp.U
        self.count = count  # the line's length (as an int: the bands of _march_loop)
        self.width = lines_per_image if not rows else count  # the image's width (as an int: the bands)
        n, lines_per_image = dr.opaque(U, count), dr.opaque(U, lines_per_image)  # (kernel parameters)
        lane = dr.arange(U, n_lanes)
        self.bi = lane // lines_per_image
        self.line = lane - self.bi * lines_per_image
        self.n, self.rows = n, rows
        self.stride = U(1) if rows else lines_per_image  # along a row: the next pixel; down a column: W further
        self.base = self.bi * hw + (self.line * n if rows else self.line)  # a row starts at y * W; a column at x
        self.dr, self.tp, self.zf, self.vf, self.n_lanes, self.hw = dr, tp, zf, vf, n_lanes, hw

    def at(self, j):
        """The flat pixel index of position ``j`` along the line."""
        return self.base + j * self.stride

    def read(self, j, inside):
        """``1/z`` and the surface flag at position ``j`` (clamped into the line; false where not ``inside``)."""
        return _inverse(self.dr, self.tp, self.zf, self.vf, self.at(self.dr.minimum(j, self.n - 1)), inside)


# the rows a march down the columns runs in one kernel (_march_loop), at a width of _BAND_WIDTH or
# more; a narrower image takes as many more rows as keep a band's bytes (a small image: one band)
_BAND, _BAND_WIDTH = 64, 1024


def _march_loop(dr, tp, line: _Line, state, step, outputs: list):
    """``dr.while_loop`` over the line's positions, the counter first in ``state``. Down the columns,
    in bands of ``_BAND`` rows (more in an image narrower than ``_BAND_WIDTH``), one kernel each,
    the state carried from band to band as the arrays
    the last one evaluated: a SIMD packet marching 16 neighbouring columns down the whole image
    touches a new page of every array at each row, more pages than the TLB holds, and the next
    packet touches them all again; within a band the pages stay few (down the columns the march took
    three times as long per step as along the rows; docs/kernel.md, "The surface texture").
    ``outputs``: the arrays ``step`` scatters into, evaluated with each band."""
    band = _BAND * max(1, _BAND_WIDTH // max(line.width, 1))
    if line.rows or line.count <= band:
        return dr.while_loop(state, lambda j, *_: j < line.n, step)
    for start in range(0, line.count, band):
        end = dr.opaque(tp.U, min(line.count, start + band))  # (a parameter: every band is one kernel)
        state = dr.while_loop(state, lambda j, *_, end=end: j < end, step)
        dr.eval(*state, *outputs)
    return state


def _march_forward(dr, tp, line: _Line, first):
    """Along the line, each pixel's run start (``first``). At step ``j`` the pair ``(j-1, j)`` is
    tested, with ``p = j-2`` and ``q = j+1``: the window ``(j-2, j-1, j)`` slides along, so a step
    reads one new pixel."""
    F, U = tp.F, tp.U
    n = line.n
    zero, no = F(0.0), dr.zeros(tp.B, line.n_lanes)
    iz0, ok0 = line.read(U(0), dr.full(tp.B, True, line.n_lanes))

    def step(j, start, p, ok_p, a, ok_a, bb, ok_b):
        q, ok_q = line.read(j + 1, j + 1 < n)
        starts = (j == 0) | _cut(dr, tp, p, ok_p, a, ok_a, bb, ok_b, q, ok_q)
        start = dr.select(starts, j, start)
        dr.scatter(first, start, line.at(j))
        return j + 1, start, a, ok_a, bb, ok_b, q, ok_q

    _march_loop(dr, tp, line, (U(0), U(0), zero, no, zero, no, iz0, ok0), step, [first])


def _thickness(dr, tp, line: "_Line", finish, bound, z, ok, inv_f, j):
    """With ``finish = (the rows' bounds, the cap)``, down a column: the pixel's thickness from its
    two bounds (thickness._estimate: the smaller, plus one pixel's footprint ``z / f``, at most the
    cap, 0 without a surface); else the bound itself."""
    if finish is None:
        return bound
    row_width, cap = finish
    thick = dr.minimum(dr.gather(tp.F, row_width, line.at(j)), bound) + z * inv_f
    if cap is not None:
        thick = dr.minimum(thick, cap)
    return dr.select(ok, thick, tp.F(0.0))


def _march_backward(dr, tp, line: _Line, kf, first, width, finish=None):
    """Along the line backward, each pixel's run width (thickness._run_width: the world distance
    between the run's two ends; with ``finish``, the pixel's thickness, :func:`_thickness`), the
    run's start read from ``first``. At step ``j`` the pair ``(j, j+1)`` is tested, with
    ``p = j-1`` and ``q = j+2``; the window ``(j, j+1, j+2)`` slides."""
    F, U = tp.F, tp.U
    n = line.n
    zero, no = F(0.0), dr.zeros(tp.B, line.n_lanes)
    rays = _Rays(dr, tp, line, kf)
    last_j = n - 1
    iz_last, ok_last = line.read(last_j, ~no)

    def step(i, end, z_end, a, ok_a, bb, ok_b, q, ok_q):
        j = last_j - i
        p, ok_p = line.read(dr.select(j > 0, j - 1, U(0)), j > 0)
        ends = (j == last_j) | _cut(dr, tp, p, ok_p, a, ok_a, bb, ok_b, q, ok_q)
        end = dr.select(ends, j, end)
        zj = rays.z(j, ok_a)  # (a run with a surface has one at both ends)
        z_end = dr.select(ends, zj, z_end)
        start = dr.gather(U, first, line.at(j))
        bound = rays.distance(rays.z(start, ok_a), rays.along(start), z_end, rays.along(end))
        dr.scatter(width, _thickness(dr, tp, line, finish, bound, zj, ok_a, rays.inv_f, j), line.at(j))
        return i + 1, end, z_end, p, ok_p, a, ok_a, bb, ok_b

    _march_loop(dr, tp, line, (U(0), U(0), F(1.0), iz_last, ok_last, zero, no, zero, no), step, [width])


def _texel_pass(dr, tp, zf, vf, out, thick, w, h, hw, n_lanes):
    """One lane per pixel: its texel's four values, from the ``1/z`` of it and its four neighbours
    and its thickness (``thick``, the column march's; ``None``: 0). ``out``: the texels' array, or
    a packed buffer's (floats, halves) views (surface_texels(packed=True))."""
    F, U = tp.F, tp.U
    lane = dr.arange(U, n_lanes)
    bi = lane // hw
    p = lane - bi * hw
    y = p // w
    x = p - y * w
    iz, ok = _inverse(dr, tp, zf, vf, lane)

    def neighbour(index, exists):
        return _inverse(dr, tp, zf, vf, index, exists)

    def eighth(v):
        v2 = v * v
        v4 = v2 * v2
        return v4 * v4

    def side_weights(ahead, behind, ok_ahead, ok_behind):
        """_scan._side_weights: each side the eighth power of the other's magnitude over the larger."""
        scale = dr.maximum(dr.abs(ahead), dr.abs(behind))
        scale = dr.select(scale == 0, F(1.0), scale)
        wa = dr.select(ok_ahead, eighth(behind / scale), F(0.0))
        wb = dr.select(ok_behind, eighth(ahead / scale), F(0.0))
        wa = dr.select(ok_ahead & ~ok_behind, F(1.0), wa)
        wb = dr.select(ok_behind & ~ok_ahead, F(1.0), wb)
        total = wa + wb
        return wa, wb, dr.select(ok_ahead & ok_behind & (total == 0), F(1.0), total)

    def differences(c_iz, c_ok, before, after):
        """The one-sided differences at a pixel (_scan.one_sided_differences) and whether they exist;
        ``before``, ``after``: its neighbours along the axis, each (1/z, whether a surface)."""
        (iz_p, ok_p), (iz_n, ok_n) = before, after
        ok_ahead, ok_behind = c_ok & ok_n, c_ok & ok_p
        return dr.select(ok_ahead, iz_n - c_iz, F(0.0)), dr.select(ok_behind, c_iz - iz_p, F(0.0)), ok_ahead, ok_behind

    def gradient(c_iz, c_ok, before, after):
        """_scan._gradient_block at one pixel, and whether it has a surface neighbour along the axis."""
        ahead, behind, ok_ahead, ok_behind = differences(c_iz, c_ok, before, after)
        wa, wb, total = side_weights(ahead, behind, ok_ahead, ok_behind)
        g = (wa * ahead + wb * behind) / total
        known = ok_ahead | ok_behind
        return dr.select(known, g, F(0.0)), known

    left, right, up, down = x > 0, x + 1 < w, y > 0, y + 1 < h
    n_left, n_right = neighbour(lane - 1, left), neighbour(lane + 1, right)
    n_up, n_down = neighbour(lane - w, up), neighbour(lane + w, down)
    g_u, known_u = gradient(iz, ok, n_left, n_right)
    g_v, known_v = gradient(iz, ok, n_up, n_down)

    def fill(g, along, across, before, after, has_before, has_after, has_along_before, has_along_after):
        """_scan.fill_lone_gradients at one pixel: the gradient along ``along`` (an index step) of its
        neighbours ``across`` (``before`` and ``after`` it, read above), weighted by the differences
        to them."""
        ahead, behind, ok_ahead, ok_behind = differences(iz, ok, before, after)
        g_b, known_b = gradient(*before, neighbour(lane - across - along, has_before & has_along_before),
                                neighbour(lane - across + along, has_before & has_along_after))
        g_a, known_a = gradient(*after, neighbour(lane + across - along, has_after & has_along_before),
                                neighbour(lane + across + along, has_after & has_along_after))
        ok_ahead, ok_behind = ok_ahead & known_a, ok_behind & known_b
        wa, wb, total = side_weights(ahead, behind, ok_ahead, ok_behind)
        return dr.select(ok_ahead | ok_behind, (wa * g_a + wb * g_b) / total, g)

    # (rare: a symbolic branch, which a packet with no such pixel skips)
    g_u = dr.if_stmt((g_u,), ok & ~known_u, lambda g: fill(g, 1, w, n_up, n_down, up, down, left, right), lambda g: g)
    g_v = dr.if_stmt((g_v,), ok & ~known_v, lambda g: fill(g, w, 1, n_left, n_right, left, right, up, down), lambda g: g)
    thickness = F(0.0) if thick is None else dr.gather(F, thick, lane)
    # one packet scatter of the texel's four values (four scalar scatters into one array would end the
    # kernel at the second and start another that computes everything again: docs/kernel.md)
    texel = (bi * (h + 2) + y + 1) * (w + 2) + x + 1
    if isinstance(out, tuple):  # packed: 1/z, then the relative gradient as two halves (one packet)
        floats, halves = out
        inverse = 1.0 / dr.select(iz > 0, iz, F(1.0))
        relative = [dr.clip(dr.select(iz > 0, g * inverse, F(0.0)), -65504.0, 65504.0) for g in (g_u, g_v)]
        dr.scatter(floats, iz, 2 * texel)
        dr.scatter(halves, tp.F2h(*(tp.F16(r) for r in relative)), 2 * texel + 1)
        return
    dr.scatter(out, tp.F4(iz, g_u, g_v, thickness), texel)


class _Faces(NamedTuple):
    """What the faces' marches read and write besides the extent's (thickness.face_thickness)."""

    normal: object  # (B, 3, H, W) flat: unit view-space normals facing the camera
    ahead: object  # per pixel, the bounds the forward march found (its run's and face's first end)
    crease: float  # CREASE_COSINE
    slope: float  # SILHOUETTE_SLOPE (infinite: no silhouette bound)


class _Rays:
    """Per lane of a :class:`_Line`: the pixel rays' coordinates along and across it, ``1/f``, the
    world distance between two of its pixels (thickness._distance) and what the faces read."""

    def __init__(self, dr, tp, line: "_Line", kf):
        F = tp.F
        bi = line.bi
        fx, fy = dr.gather(F, kf, bi * 4), dr.gather(F, kf, bi * 4 + 1)
        cx, cy = dr.gather(F, kf, bi * 4 + 2), dr.gather(F, kf, bi * 4 + 3)
        # the ray's x varies along a row, its y (the line's) is fixed; down a column the reverse
        self.c, self.f = (cx, fx) if line.rows else (cy, fy)
        self.across = (F(line.line) - cy) / fy if line.rows else (F(line.line) - cx) / fx
        self.inv_f = dr.rsqrt(fx * fy)
        self.dr, self.tp, self.line = dr, tp, line

    def along(self, j):
        return (self.tp.F(j) - self.c) / self.f

    def z(self, j, ok):
        """The depth at ``j`` where it holds a surface, else 1 (thickness._estimate's ``block``)."""
        return self.dr.select(ok, self.dr.gather(self.tp.F, self.line.zf, self.line.at(j), ok), self.tp.F(1.0))

    def distance(self, zi, ri, zj, rj):
        """thickness._distance between pixels ``i`` and ``j`` of the line, given their depths and
        along-coordinates."""
        dz = zj - zi
        d_along = rj * zj - ri * zi
        d_across = self.across * dz
        return self.dr.sqrt(d_along * d_along + d_across * d_across + dz * dz)

    def normal(self, faces: _Faces, j, ok):
        """The normal at ``j`` (zero where ``ok`` is false)."""
        line, hw = self.line, self.line.hw
        at = line.at(j) + 2 * line.bi * hw  # (B, 3, H, W): channel c of pixel p at (3 bi + c) HW + p
        return [self.dr.gather(self.tp.F, faces.normal, at + c * hw, ok) for c in range(3)]

    def point(self, zj, rj):
        """The view-space point of a pixel of the line (ray times depth)."""
        x = rj * zj if self.line.rows else self.across * zj
        y = self.across * zj if self.line.rows else rj * zj
        return x, y, zj

    def cos_view(self, n, rj):
        """The view ray's cosine to the normal ``n`` at a pixel, at least 0.05 (thickness._face_bounds)."""
        x, y = (rj, self.across) if self.line.rows else (self.across, rj)
        c = self.dr.abs(n[0] * x + n[1] * y + n[2]) * self.dr.rsqrt(x * x + y * y + 1.0)
        return self.dr.maximum(c, 0.05)


def _behind(p_other, p_end, n_end):
    """The other pixel's point lies behind the end pixel's tangent plane (a convex crease)."""
    return ((p_other[0] - p_end[0]) * n_end[0] + (p_other[1] - p_end[1]) * n_end[1]
            + (p_other[2] - p_end[2]) * n_end[2]) < 0


def _face_end(dr, rays: _Rays, inf, inside, cut, turn, zj, rj, nj, z_o, r_o, f_z, f_r, rim_num):
    """At pixel ``j`` of a march, with ``o`` the pixel beyond it across the pair just tested (``cut``:
    a depth edge there; ``turn``: a crease): a face boundary there completes the face beyond, whose
    other end is ``(f_z, f_r)``, and it bounds ``j``'s face where the two meet at a convex crease with
    no depth edge (thickness._face_bounds: the rim's width plus a pixel's footprint, the numerator of
    the rim bound; inf elsewhere). The face's end and numerator, updated. (thickness._distance is
    symmetric to the bit: swapping its ends negates both differences.)"""
    face = cut | turn
    plate = inside & ~cut & _behind(rays.point(z_o, r_o), rays.point(zj, rj), nj)
    width = rays.distance(f_z, f_r, z_o, r_o)
    rim_num = dr.select(face, dr.select(plate, width + z_o * rays.inv_f, inf), rim_num)
    return dr.select(face, zj, f_z), dr.select(face, rj, f_r), rim_num


def _end_bounds(dr, rays: _Rays, inf, slope, rim_num, nj, zj, rj, outline, z_run, r_run):
    """Pixel ``j``'s bounds toward one end: the rim's over its view cosine, less its footprint, and
    with a finite ``slope`` that many times its distance to its run's end where that is an outline."""
    bound = dr.maximum(rim_num / rays.cos_view(nj, rj) - zj * rays.inv_f, 0.0)
    if slope is not None:
        bound = dr.minimum(bound, dr.select(outline, slope * rays.distance(zj, rj, z_run, r_run), inf))
    return bound


def _turn(inside, n_a, n_b, crease):
    """The normals of two neighbouring pixels turn by more than the crease (thickness._face_bounds)."""
    return inside & ((n_a[0] * n_b[0] + n_a[1] * n_b[1] + n_a[2] * n_b[2]) < crease)


def _faces_setup(dr, tp, line: _Line, kf, faces: _Faces):
    """What both faces' marches start from: the line's rays, infinity, a zero and a false per lane,
    and the silhouette slope (``None`` where infinite) and the crease as kernel parameters."""
    F = tp.F
    slope = dr.opaque(F, faces.slope) if math.isfinite(faces.slope) else None
    return (_Rays(dr, tp, line, kf), F(math.inf), F(0.0), dr.zeros(tp.B, line.n_lanes), slope,
            dr.opaque(F, faces.crease))


def _faces_forward(dr, tp, line: _Line, kf, faces: _Faces, first):
    """thickness._face_bounds toward each run's and face's first end, along the line: each pixel's run
    start (``first``) and the smaller of its silhouette bound (``slope`` times the distance to its
    run's first pixel, where that is an outline) and its rim bound (the face before a convex crease
    at its face's first pixel, over the pixel's view cosine) into ``faces.ahead``. At step ``j`` the
    pair ``(j-1, j)`` is tested (the window as in :func:`_march_forward`)."""
    F, U = tp.F, tp.U
    n = line.n
    rays, inf, zero, no, slope, crease = _faces_setup(dr, tp, line, kf, faces)
    iz0, ok0 = line.read(U(0), ~no)
    n0 = rays.normal(faces, U(0), ok0)

    def step(j, start, z_start, r_start, outline, f_z, f_r, rim_num, z_prev, r_prev, nx, ny, nz,
             p, ok_p, a, ok_a, bb, ok_b):
        q, ok_q = line.read(j + 1, j + 1 < n)
        inside = j > 0
        cut = ~inside | _cut(dr, tp, p, ok_p, a, ok_a, bb, ok_b, q, ok_q)  # between j-1 and j
        zj, rj = rays.z(j, ok_b), rays.along(j)
        nj = rays.normal(faces, j, ok_b)
        turn = _turn(inside, (nx, ny, nz), nj, crease)
        # a run starts at j: whether j-1 beyond it is an outline (empty, or farther by more than the
        # cut test's tolerance)
        start = dr.select(cut, j, start)
        z_start, r_start = dr.select(cut, zj, z_start), dr.select(cut, rj, r_start)
        outline = dr.select(cut, inside & (~ok_a | (a < (1.0 - EDGE_TOLERANCE) * bb)), outline)
        # a face starts at j: the face before it, [its start, j-1], is complete
        f_z, f_r, rim_num = _face_end(dr, rays, inf, inside, cut, turn, zj, rj, nj, z_prev, r_prev, f_z, f_r, rim_num)
        bound = _end_bounds(dr, rays, inf, slope, rim_num, nj, zj, rj, outline, z_start, r_start)
        dr.scatter(first, start, line.at(j))
        dr.scatter(faces.ahead, bound, line.at(j))
        return (j + 1, start, z_start, r_start, outline, f_z, f_r, rim_num, zj, rj, nj[0], nj[1], nj[2],
                a, ok_a, bb, ok_b, q, ok_q)

    state = (U(0), U(0), F(1.0), zero, no, F(1.0), zero, inf, F(1.0), zero, *n0, zero, no, zero, no, iz0, ok0)
    _march_loop(dr, tp, line, state, step, [first, faces.ahead])


def _faces_backward(dr, tp, line: _Line, kf, faces: _Faces, first, width, finish=None):
    """Along the line backward, each pixel's bound along it (thickness._face_bounds): the smallest of
    its run's width, the forward march's bounds and the same two bounds toward its run's and face's
    last end (with ``finish``, the pixel's thickness, :func:`_thickness`). At step ``j`` the pair
    ``(j, j+1)`` is tested (the window as in :func:`_march_backward`)."""
    F, U = tp.F, tp.U
    n = line.n
    rays, inf, zero, no, slope, crease = _faces_setup(dr, tp, line, kf, faces)
    last_j = n - 1
    iz_last, ok_last = line.read(last_j, ~no)

    def step(i, z_end, r_end, outline, f_z, f_r, rim_num, z_next, r_next, nx, ny, nz, a, ok_a, bb, ok_b, q, ok_q):
        j = last_j - i
        p, ok_p = line.read(dr.select(j > 0, j - 1, U(0)), j > 0)
        inside = j < last_j
        cut = ~inside | _cut(dr, tp, p, ok_p, a, ok_a, bb, ok_b, q, ok_q)  # between j and j+1
        zj, rj = rays.z(j, ok_a), rays.along(j)
        nj = rays.normal(faces, j, ok_a)
        turn = _turn(inside, nj, (nx, ny, nz), crease)
        # a run ends at j (j+1 beyond it an outline or not)
        z_end, r_end = dr.select(cut, zj, z_end), dr.select(cut, rj, r_end)
        outline = dr.select(cut, inside & (~ok_b | (bb < (1.0 - EDGE_TOLERANCE) * a)), outline)
        # a face ends at j: the face after it, [j+1, its end], is complete
        f_z, f_r, rim_num = _face_end(dr, rays, inf, inside, cut, turn, zj, rj, nj, z_next, r_next, f_z, f_r, rim_num)
        start = dr.gather(U, first, line.at(j))
        bound = rays.distance(rays.z(start, ok_a), rays.along(start), z_end, r_end)  # the run's width
        bound = dr.minimum(bound, dr.gather(F, faces.ahead, line.at(j)))
        bound = dr.minimum(bound, _end_bounds(dr, rays, inf, slope, rim_num, nj, zj, rj, outline, z_end, r_end))
        dr.scatter(width, _thickness(dr, tp, line, finish, bound, zj, ok_a, rays.inv_f, j), line.at(j))
        return i + 1, z_end, r_end, outline, f_z, f_r, rim_num, zj, rj, nj[0], nj[1], nj[2], p, ok_p, a, ok_a, bb, ok_b

    n_last = rays.normal(faces, last_j, ok_last)
    state = (U(0), F(1.0), zero, no, F(1.0), zero, inf, F(1.0), zero, *n_last, iz_last, ok_last, zero, no, zero, no)
    _march_loop(dr, tp, line, state, step, [width])
