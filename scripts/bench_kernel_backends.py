"""Two candidate kernel back ends for the scan, on the same sketch: Dr.Jit (LLVM) and numba.

    python scripts/bench_kernel_backends.py --out docs/results    # ~1 min on 2 cores

The sketch is the plain horizon loop the fast path is built around, written once per back end:
per pixel, 4 slices x 2 sides x 8 steps, a bilinear read of 1/z at each step, the horizon cosine
from homogeneous points, and the running maximum per side (the sum of the maxima is returned, so
that no compiler can drop the reads). Both run on every core of the machine. For each: the first
call (compile included, in a fresh cache directory), then the median of warm calls, in samples
per second (pixels x slices x steps x 2). The two results are compared with each other.

This is how the back end of torchocc's kernel was chosen (docs/kernel.md, "Choosing the back
end"); numba is not a dependency of torchocc and is skipped where it does not import.
Writes bench_kernel_backends.json and .md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time

import numpy as np

try:  # @dr.syntax re-reads the function's source against the module's globals
    import drjit as dr
    from drjit.llvm import Float, UInt32
except ImportError:
    dr = None

SLICES, STEPS, RADIUS_PX = 4, 8, 40.0


def test_depth(width: int, height: int) -> np.ndarray:
    """A tilted floor with a field of boxes on it (view z, float32)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    z = 2.0 + 3.0 * (v / height)
    boxes = ((u // 64 + v // 64) % 3 == 0) & ((u % 64) > 16) & ((v % 64) > 16)
    return np.where(boxes, z - 0.3, z).astype(np.float32)


# ------------------------------------------------------------------------------------------- Dr.Jit
def drjit_sketch():
    @dr.syntax
    def scan(iz_flat, width, height, f):
        idx = dr.arange(UInt32, dr.width(iz_flat))
        px, py = Float(idx % width), Float(idx // width)
        rx, ry = (px - 0.5 * Float(width)) / f, (py - 0.5 * Float(height)) / f
        iz0 = dr.gather(Float, iz_flat, idx)
        total = Float(0.0)
        s = UInt32(0)
        while s < SLICES:
            phi = (Float(s) + 0.5) * (math.pi / SLICES)
            du, dv = dr.cos(phi), dr.sin(phi)
            for side in (1.0, -1.0):
                best = Float(-1.0)
                j = UInt32(0)
                while j < STEPS:
                    t = (Float(j) + 0.5) * (RADIUS_PX / STEPS)
                    x = dr.clip(px + side * du * t, 0.0, Float(width) - 1.001)
                    y = dr.clip(py + side * dv * t, 0.0, Float(height) - 1.001)
                    x0, y0 = dr.floor(x), dr.floor(y)
                    fx, fy = x - x0, y - y0
                    i = UInt32(y0) * width + UInt32(x0)
                    a = dr.gather(Float, iz_flat, i)
                    b = dr.gather(Float, iz_flat, i + 1)
                    c = dr.gather(Float, iz_flat, i + width)
                    d = dr.gather(Float, iz_flat, i + width + 1)
                    iz = dr.lerp(dr.lerp(a, b, fx), dr.lerp(c, d, fx), fy)
                    # S - P ∝ r_q - iz P with P = r / iz0 (homogeneous points); V = -r / |r|
                    qx, qy = (x - 0.5 * Float(width)) / f, (y - 0.5 * Float(height)) / f
                    k = iz / iz0
                    sx, sy, sz = qx - k * rx, qy - k * ry, 1.0 - k
                    inv_len_r = dr.rsqrt(rx * rx + ry * ry + 1.0)
                    cos = -(sx * rx + sy * ry + sz) * inv_len_r * dr.rsqrt(sx * sx + sy * sy + sz * sz + 1e-12)
                    best = dr.maximum(best, cos)
                    j += 1
                total += best
            s += 1
        return total

    def run(depth: np.ndarray):
        h, w = depth.shape
        iz = Float(np.ascontiguousarray((1.0 / depth).reshape(-1)))
        width, height = dr.opaque(UInt32, w), dr.opaque(UInt32, h)
        out = scan(iz, width, height, dr.opaque(Float, 0.8 * w))
        dr.eval(out)
        return out.numpy().reshape(h, w)

    return run


# ------------------------------------------------------------------------------------------- numba
def numba_sketch():
    import numba

    @numba.njit(parallel=True, fastmath=True, cache=True)
    def scan(iz_img, f):
        h, w = iz_img.shape
        out = np.empty((h, w), dtype=np.float32)
        for yy in numba.prange(h):
            for xx in range(w):
                px, py = np.float32(xx), np.float32(yy)
                rx, ry = (px - 0.5 * w) / f, (py - 0.5 * h) / f
                iz0 = iz_img[yy, xx]
                inv_len_r = 1.0 / math.sqrt(rx * rx + ry * ry + 1.0)
                total = np.float32(0.0)
                for s in range(SLICES):
                    phi = (s + 0.5) * (math.pi / SLICES)
                    du, dv = math.cos(phi), math.sin(phi)
                    for side in (1.0, -1.0):
                        best = np.float32(-1.0)
                        for j in range(STEPS):
                            t = (j + 0.5) * (RADIUS_PX / STEPS)
                            x = min(max(px + side * du * t, 0.0), w - 1.001)
                            y = min(max(py + side * dv * t, 0.0), h - 1.001)
                            x0, y0 = math.floor(x), math.floor(y)
                            fx, fy = x - x0, y - y0
                            xi, yi = int(x0), int(y0)
                            a, b = iz_img[yi, xi], iz_img[yi, xi + 1]
                            c, d = iz_img[yi + 1, xi], iz_img[yi + 1, xi + 1]
                            iz = (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy
                            qx, qy = (x - 0.5 * w) / f, (y - 0.5 * h) / f
                            k = iz / iz0
                            sx, sy, sz = qx - k * rx, qy - k * ry, 1.0 - k
                            cos = -(sx * rx + sy * ry + sz) * inv_len_r / math.sqrt(sx * sx + sy * sy + sz * sz + 1e-12)
                            best = max(best, cos)
                        total += best
                out[yy, xx] = total
        return out

    def run(depth: np.ndarray):
        return scan(np.ascontiguousarray(1.0 / depth, dtype=np.float32), np.float32(0.8 * depth.shape[1]))

    return run


def measure(name: str, make, depth: np.ndarray, repeats: int) -> dict:
    start = time.perf_counter()
    run = make()
    out = run(depth)
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run(depth)
        times.append(time.perf_counter() - start)
    warm = statistics.median(times)
    samples = depth.size * SLICES * STEPS * 2
    return {"backend": name, "first_call_s": first, "warm_ms": 1e3 * warm, "msamples_per_s": samples / warm / 1e6,
            "out": out}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1920x1080")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default="docs/results")
    args = parser.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    depth = test_depth(w, h)
    cache = tempfile.mkdtemp(prefix="kernel-cache-")  # cold compiles: neither back end's disk cache is warm
    os.environ["NUMBA_CACHE_DIR"] = cache
    rows = []
    if dr is not None:
        rows.append(measure("drjit (LLVM)", drjit_sketch, depth, args.repeats))
    else:
        print("drjit: skipped (not installed)")
    try:
        import numba  # noqa: F401
        rows.append(measure("numba (parallel)", numba_sketch, depth, args.repeats))
    except ImportError as error:
        print(f"numba: skipped ({error})")
    agree = share = None
    if len(rows) == 2:
        difference = np.abs(rows[0]["out"] - rows[1]["out"])
        agree, share = float(difference.max()), float((difference > 1e-3).mean())
    for row in rows:
        row.pop("out")
    from torchocc.evaluation import machine

    result = {"size": args.size, "slices": SLICES, "steps": STEPS, "rows": rows, "max_abs_difference": agree, "share_above_1e-3": share,
              "machine": machine("cpu"), "command": "python scripts/bench_kernel_backends.py " + " ".join(argv or sys.argv[1:])}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_kernel_backends.json"), "w") as fh:
        json.dump(result, fh, indent=2)
    lines = [f"# Kernel back ends: the plain horizon loop at {args.size} ({SLICES} slices x {STEPS} steps x 2 sides)", "",
             f"`{result['command']}` on {result['machine']}.", "",
             "| back end | first call (compile), s | warm, ms | Msamples/s |", "|---|---|---|---|"]
    lines += [f"| {r['backend']} | {r['first_call_s']:.2f} | {r['warm_ms']:.1f} | {r['msamples_per_s']:.0f} |" for r in rows]
    if agree is not None:
        lines += ["", f"The per-pixel sums of 8 cosines differ by more than 1e-3 on {100 * share:.3f}% of the pixels, by "
                  f"{agree:.2e} at most: numba computes the sample positions in float64 (Python floats promote), Dr.Jit "
                  "in float32, so at a depth edge the two can read different texel quads."]
    with open(os.path.join(args.out, "bench_kernel_backends.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
