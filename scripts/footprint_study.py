"""Thin occluders between the steps: does reading the nearest depth over each step's footprint beat
sampling the slice more densely? A design study of the bitmask model (the default), against the
ray-traced AO of the mesh on every built-in scene (R = 1), with and without the second depth layer.

    python scripts/footprint_study.py --out docs/results        # ~5 min on 2 cores
    python scripts/footprint_study.py --quick --out /tmp/fp       # smoke run

A step of the "high" preset (2 slices x 16 steps) sees one point of the screen interval it stands
for (its footprint, from the midpoint to the previous step to the midpoint to the next). A thin
object that lies between two steps is not seen at all: a board a few pixels tall seen edge-on, the
worst built-in scene (shelves). The remedy proposed for it is to read the nearest surface over the
footprint from a min-depth pyramid (docs/bitmask.md, "Thin occluders between the steps", says what
EEVEE's HiZ holds instead). This script measures three ways of
doing that, each adding to every step an extra slab at the step's position with the nearest depth
found, not widened over the footprint and joined to nothing (the step's own sample is unchanged):

* ``nearest of M on the slice``: M extra reads spread evenly over the footprint on the slice line,
  the nearest one kept (the cost of M more reads per step; what a pyramid approximates);
* ``max-1/z pyramid``: one read of a pyramid of the largest ``1/z`` per 2^L x 2^L block, at the level
  of the footprint's width (``L = floor(log2 width)``, or one finer), with the second layer's value
  or the thickness estimate of the texel that holds it;
* ``nearest-surface pyramid``: as the last, but each block holds its nearest surface as a *plane*
  (the texel's ``1/z`` and screen gradient, chosen as the largest ``1/z`` extrapolated to the block's
  centre), read as that plane at the step's position: a slanted floor then no longer occludes itself.

and compares them with more steps through the library (the kernel) at 32 and 64. These variants are
not library options: the scan loop here is the torch path's (``torchocc._scan``), with the extra
slab added, and run by substituting it for ``_scan.scan_rows`` during each call. Writes
footprint_study.json and footprint_study.md.
"""

from __future__ import annotations

import argparse
import contextlib
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import _scan, scenes
from torchocc.evaluation import evaluate, load_frames, machine, mae_bias_cells, mean_and_worst, write_report
from torchocc.gtao import PRESETS

RADIUS = 1.0


# --- the extra slab per step ---------------------------------------------------------------------

def _nearest_on_slice(count: int):
    """A ``find(texture, back, frame, base, t, below, above, fxy, opts)`` that reads ``count`` points
    evenly over the footprint on the slice line and returns the nearest one's :class:`_scan.Samples`
    and second-layer value."""

    def find(texture, back, frame, base, t, below, above, fxy, opts, shape):
        best = None
        for i in range(count):
            ts = (t - below + (i + 0.5) / count * (below + above)).expand(shape)
            positions = _scan.sample_grid(*base, ts, frame, opts.flat_reads)
            smp = _scan.sample_cosines(frame, texture, ts, fxy, base, positions, opts)
            b_iz = _scan._read_back(back, positions, opts) if back is not None else None
            key = smp.iz if smp.off_plane is None else smp.iz * (smp.off_plane < 1.0)
            if best is None:
                best = (key, smp, b_iz)
                continue
            take = key > best[0]
            fields = [torch.where(take, a, b) if torch.is_tensor(a) else a for a, b in zip(smp, best[1])]
            best = (torch.where(take, key, best[0]), _scan.Samples(*fields),
                    None if b_iz is None else torch.where(take, b_iz, best[2]))
        return best[1], best[2]

    return find


class _Pyramid:
    """Per level ``L`` the texel fields ``(1/z, d/du, d/dv, u, v[, thickness][, back 1/z])`` of the
    chosen texel of each 2^L block of the framed texture (level 0: every texel)."""

    def __init__(self, texture, back, planes: bool):
        s = texture.surface
        b, _, th, tw = s.shape
        v, u = torch.meshgrid(torch.arange(th, dtype=s.dtype), torch.arange(tw, dtype=s.dtype), indexing="ij")
        fields = [s[:, 0], s[:, 1], s[:, 2], u.expand(b, th, tw), v.expand(b, th, tw)]
        self.thickness = s.shape[1] == 4
        if self.thickness:
            fields.append(s[:, 3])
        if back is not None:
            fields.append(back.image[:, 0])
        level = torch.stack([f.contiguous() for f in fields], 1)
        self.levels, size = [level], 1
        while min(level.shape[-2:]) > 1:
            size *= 2
            f, h2, w2 = level.shape[1], (level.shape[-2] + 1) // 2, (level.shape[-1] + 1) // 2
            pad = torch.zeros(b, f, 2 * h2, 2 * w2, dtype=s.dtype)
            pad[:, :, :level.shape[-2], :level.shape[-1]] = level
            kids = pad.view(b, f, h2, 2, w2, 2).permute(0, 1, 2, 4, 3, 5).reshape(b, f, h2, w2, 4)
            iz = kids[:, 0]
            if planes:  # the largest 1/z of each child's plane at the block's centre, at most its own
                cv = (torch.arange(h2, dtype=s.dtype) * size + (size - 1) / 2).view(1, h2, 1, 1)
                cu = (torch.arange(w2, dtype=s.dtype) * size + (size - 1) / 2).view(1, 1, w2, 1)
                key = torch.minimum(iz + kids[:, 1] * (cu - kids[:, 3]) + kids[:, 2] * (cv - kids[:, 4]), iz)
            else:
                key = iz
            key = torch.where(iz > 0, key, -1.0)
            choice = key.argmax(-1, keepdim=True).unsqueeze(1).expand(b, f, h2, w2, 1)
            level = kids.gather(-1, choice).squeeze(-1)
            self.levels.append(level)

    def read(self, level, u, v):
        """The fields of the texel of ``level`` (per sample) over framed position ``(u, v)``."""
        ui, vi = torch.round(u).long(), torch.round(v).long()
        out = torch.zeros((self.levels[0].shape[1],) + u.shape, dtype=u.dtype)
        b = u.shape[0]
        bi = torch.arange(b).view((b,) + (1,) * (u.dim() - 1)).expand_as(u)
        for index, fields in enumerate(self.levels):
            sel = level == index
            if not bool(sel.any()):
                continue
            h, w = fields.shape[-2:]
            ul, vl = (ui >> index).clamp(max=w - 1), (vi >> index).clamp(max=h - 1)
            for f in range(fields.shape[1]):
                out[f] = torch.where(sel, fields[:, f][bi, vl, ul], out[f])
        return out


def _pyramid(planes: bool, finer: int):
    """A ``find`` that reads the pyramid at level ``floor(log2 width) - finer`` of the footprint."""
    cache = {}

    def find(texture, back, frame, base, t, below, above, fxy, opts, shape):
        key = (texture.surface, None if back is None else back.image)
        if cache.get("key") is None or any(a is not b for a, b in zip(cache["key"], key)):
            cache.update(key=key, pyramid=_Pyramid(texture, back, planes))
        pyramid = cache["pyramid"]
        gx, gy, _ = _scan.sample_grid(*base, t, frame, True)
        u = ((gx + 1.0) * ((texture.width - 1) / 2)).clamp(0, texture.width - 1).expand(shape)
        v = ((gy + 1.0) * ((texture.height - 1) / 2)).clamp(0, texture.height - 1).expand(shape)
        width = (below + above).expand(shape)
        level = (torch.floor(torch.log2(width.clamp_min(1.0))) - finer).clamp(0, len(pyramid.levels) - 1).long()
        c = pyramid.read(level, u, v)
        iz_c = c[0]
        iz = torch.minimum(iz_c + c[1] * (u - c[3]) + c[2] * (v - c[4]), iz_c) if planes else iz_c
        hit = (iz_c > 0) & (iz > 0)
        iz = torch.where(hit, iz, 0.0)
        k = 5
        thickness = None
        if pyramid.thickness:
            thickness, k = c[k], k + 1
        b_iz = torch.where(c[k] > 0, c[k], -1.0) if back is not None else None
        ts = t.expand(shape)
        cos_num = frame.neg_ray_len + ts * frame.slope + iz * frame.point_len
        across = ts * ts * frame.across2
        dist2 = across + cos_num * cos_num
        inv = torch.rsqrt(dist2)
        smp = _scan.Samples(ts, iz, hit, cos_num, across, cos_num * inv, inv,
                            _scan.falloff_weight(dist2 * inv, iz, hit, opts), None, None, thickness)
        return smp, b_iz

    return find


def _scan_rows_with(find):
    """``_scan.scan_rows`` for the bitmask with one extra, isolated and unwidened slab per step at the
    nearest depth that ``find`` reports over the step's footprint."""

    def scan_rows(texture, back, frame, step_noise, fxy, r0, opts):
        rows, w = frame.reach.shape[-2:]
        base = _scan._grid_base(texture, rows, w, r0, frame.reach.dtype, frame.reach.device)
        state = _scan.bitmask_start(frame, texture, base, opts)
        zero = torch.zeros_like(state.front_iz)
        for j in range(opts.step_count):
            t = _scan.sample_distance(frame, step_noise, j, opts)
            positions = _scan.sample_grid(*base, t, frame, opts.flat_reads)
            samples = _scan.sample_cosines(frame, texture, t, fxy, base, positions, opts)
            back_iz = _scan._read_back(back, positions, opts) if back is not None else None
            below, above = _scan.footprint(frame, step_noise, j, t, opts)
            state = _scan.reduce_bitmask(samples, frame, back_iz, state, (below, above), opts)
            nearest, nearest_back = find(texture, back, frame, base, t, below, above, fxy, opts, state.front_iz.shape)
            alone = _scan.reduce_bitmask(nearest, frame, nearest_back, state._replace(front_iz=zero), (zero, zero), opts)
            state = state._replace(lift=torch.maximum(state.lift, alone.lift), sectors=state.sectors | alone.sectors)
        return state

    return scan_rows


@contextlib.contextmanager
def _scan_loop(scan_rows):
    original = _scan.scan_rows
    _scan.scan_rows = scan_rows
    try:
        yield
    finally:
        _scan.scan_rows = original


# (label, extra reads per step, gtao options, the scan loop or None for the library's)
VARIANTS = (
    ("\"high\" (2 x 16, the default)", "0", {}, None),
    ("\"high\" with bilinear 1/z reads (the default before plane reads)", "0", dict(depth_sampling="bilinear_inv"), None),
    ("32 steps", "16 per side", dict(steps=32), None),
    ("64 steps", "48 per side", dict(steps=64), None),
    ("nearest of 2 on the slice", "2 per step", {}, lambda: _scan_rows_with(_nearest_on_slice(2))),
    ("nearest of 4 on the slice", "4 per step", {}, lambda: _scan_rows_with(_nearest_on_slice(4))),
    ("max-1/z pyramid, level of the footprint", "1 per step", {}, lambda: _scan_rows_with(_pyramid(False, 0))),
    ("max-1/z pyramid, one level finer", "1 per step", {}, lambda: _scan_rows_with(_pyramid(False, 1))),
    ("nearest-surface pyramid, level of the footprint", "1 per step", {}, lambda: _scan_rows_with(_pyramid(True, 0))),
    ("nearest-surface pyramid, one level finer", "1 per step", {}, lambda: _scan_rows_with(_pyramid(True, 1))),
)


def run(frames, opts: dict, loop, layer: bool) -> dict:
    def estimate(g):
        options = {**PRESETS["high"], **opts}
        if loop is not None:
            options["backend"] = "torch"
        return torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, back_depth=g.back_depth if layer else None,
                             **options).visibility

    with _scan_loop(loop()) if loop is not None else contextlib.nullcontext():
        return {name: {"mae": m["mae"], "bias": m["bias"]} for name, m in evaluate(frames, RADIUS, estimate).items()}


def markdown(r: dict) -> str:
    names = r["scenes"]
    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, torch "
             f"{r['machine']['torch']}; {r['size'][0]}x{r['size'][1]}, R = {RADIUS}, the \"high\" preset (the bitmask, "
             f"thickness from the faces without the silhouette bound, or the second layer) against Embree ({r['spp']} rays per pixel). The "
             "footprint rows add one slab per step at the nearest depth found over the step's footprint "
             "(scripts/footprint_study.py says how); they are a study, not library options.", ""]
    for layer in (False, True):
        lines += [f"**{'With the second depth layer' if layer else 'The default thickness (no layer)'}**", "",
                  "| variant | extra reads | mean MAE | worst scene (MAE, bias) | shelves | table | slats | plane |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in r["rows"]:
            if row["layer"] != layer:
                continue
            per = row["scenes"]
            lines.append(f"| {row['variant']} | {row['reads']} | {mean_and_worst(per, names, 4)} | "
                         + mae_bias_cells(per, ("shelves", "table", "slats", "plane"), 4) + " |")
        lines.append("")
    lines += ["MAE (bias) per scene:", "", "| variant | layer | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for row in r["rows"]:
        lines.append(f"| {row['variant']} | {'yes' if row['layer'] else 'no'} | " + mae_bias_cells(row["scenes"], names, 4) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    w, h, spp = (64, 48, 32) if args.quick else (256, 192, 256)
    names = ["plane", "shelves"] if args.quick else scenes.names()
    frames = load_frames(names, w, h, spp=spp, seed=5)
    variants = VARIANTS[:3] + VARIANTS[4:5] + VARIANTS[8:9] if args.quick else VARIANTS
    rows = []
    for layer in (False, True):
        for label, reads, opts, loop in variants:
            per = run(frames, opts, loop, layer)
            rows.append(dict(variant=label, reads=reads, layer=layer, scenes=per))
            mean = sum(v["mae"] for v in per.values()) / len(per)
            print(f"{'layer' if layer else 'no layer'} {label}: mean {mean:.4f}", flush=True)
    command = "python scripts/footprint_study.py" + (" --quick" if args.quick else "") + f" --out {args.out}"
    result = dict(command=command, machine=machine(), size=[w, h], spp=spp, scenes=[f.name for f in frames], rows=rows)
    write_report(args.out, "footprint_study", result, markdown(result))


if __name__ == "__main__":
    main()
