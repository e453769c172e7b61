"""GTAO throughput, against a bare-gather floor measured in the same process, and peak memory.

    python scripts/bench_speed.py --compile --out docs/results  # ~5 min on 2 cores
    python scripts/bench_speed.py --quick --out /tmp/bench       # smoke run
    python scripts/bench_speed.py --profile --sizes 1920x1080    # where the time goes, by operator

Throughput is in depth samples per second: B*H*W*slices*steps*2 (each sample is one depth read,
bilinear in 1/z). The floor does the same number of reads with the same access pattern (each
slice direction and step offset of the "high" preset, the index arithmetic included) and
nothing else. Timing: torch.utils.benchmark (median of blocked_autorange). Peak memory: the
resident-set growth of a fresh subprocess running one call (CPU), for two step counts.
Writes bench_speed.json and bench_speed.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch
import torch.utils.benchmark as tb

import torchocc
from torchocc.gtao import CHUNK_SAMPLES, PRESETS


def scene_inputs(width: int, height: int, batch: int, dtype, device: str = "cpu"):
    """A plane with boxes in front (analytic, no renderer needed), ``batch`` copies, on ``device``."""
    k = torchocc.camera.intrinsics_from_fov(math.radians(60), width, height)
    rays = torchocc.camera.pixel_rays(k[None], height, width)
    depth = 3.0 / (0.3 * rays[:, 1:2] + 1.0).clamp_min(0.05)
    u = torch.arange(width).view(1, 1, 1, width)
    v = torch.arange(height).view(1, 1, height, 1)
    boxes = ((u // (width // 8)) % 2 == 0) & ((v // (height // 6)) % 2 == 0)
    depth = torch.where(boxes, depth * 0.8, depth)
    normal = torchocc.camera.normals_from_depth(depth, k[None])
    depth = depth.expand(batch, 1, height, width).to(device=device, dtype=dtype).contiguous()
    normal = normal.expand(batch, 3, height, width).to(device=device, dtype=dtype).contiguous()
    return depth, normal, k.to(device=device, dtype=dtype)


def gather_floor(depth: torch.Tensor, slices: int, steps: int) -> torch.Tensor:
    """The same number of depth reads as GTAO, along each slice direction, and nothing else."""
    b, _, h, w = depth.shape
    flat = depth.reshape(b, h * w)
    base = torch.arange(h * w, device=depth.device).view(1, -1).expand(b, -1)
    acc = torch.zeros_like(flat)
    for s in range(slices):
        phi = math.pi * (s + 0.5) / slices
        for j in range(steps):
            for sign in (1, -1):
                dist = (j + 0.5) / steps * 32.0
                offset = sign * (round(dist * math.sin(phi)) * w + round(dist * math.cos(phi)))
                idx = (base + offset).clamp(0, h * w - 1)
                acc = acc + torch.gather(flat, 1, idx)
    return acc  # returned, so a compiler cannot drop the reads


def time_it(fn, min_run_time: float) -> dict:
    m = tb.Timer(stmt="fn()", globals={"fn": fn}).blocked_autorange(min_run_time=min_run_time)
    return {"median_s": m.median, "iqr_s": m.iqr, "runs": len(m.times)}


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_probe(width: int, height: int, slices: int, steps: int, chunk: int, device: str = "cpu") -> None:
    """Peak memory growth of one GTAO call. CPU: the resident-set high-water mark, reset (Linux
    /proc/self/clear_refs) after the inputs exist, so only the call's own allocations count.
    CUDA: the caching allocator's peak above what was allocated before the call."""
    depth, normal, k = scene_inputs(width, height, 1, torch.float32, device)
    torch.set_grad_enabled(False)
    torchocc.gtao(depth[..., :8, :8], normal[..., :8, :8], k)  # warm up allocator and libraries
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        torchocc.gtao(depth, normal, k, slices=slices, steps=steps, chunk_samples=chunk)
        torch.cuda.synchronize()
        print(json.dumps({"peak_extra_mb": (torch.cuda.max_memory_allocated() - before) / 2**20}))
        return
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current RSS
    before = _status_kb("VmRSS")
    torchocc.gtao(depth, normal, k, slices=slices, steps=steps, chunk_samples=chunk)
    peak = _status_kb("VmHWM")
    print(json.dumps({"peak_extra_mb": (peak - before) / 1024.0}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--device", default="cpu", help="e.g. cuda: inputs, timing and peak memory on that device")
    parser.add_argument("--sizes", default=None, help="comma-separated WxH list (default 640x480,1920x1080,3840x2160); "
                        "--compile times the first one, e.g. --device cuda --sizes 1920x1080 --compile")
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile(fullgraph=True) at the first size (cold compile ~36 s at 640x480 "
                             "on 2 cores: the loop over blocks of rows unrolls)")
    parser.add_argument("--profile", action="store_true",
                        help="print torch.profiler's top operators of one 'high' call at the first size, and exit")
    parser.add_argument("--memory-only", action="store_true", help="rerun only the memory probes, keeping the timings in --out")
    parser.add_argument("--memory-probe", nargs=5, type=int, metavar=("W", "H", "SLICES", "STEPS", "CHUNK"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_probe:
        memory_probe(*args.memory_probe, device=args.device)
        return
    torch.set_grad_enabled(False)
    if args.compile:
        # a fresh inductor cache, so the recorded compile time is a cold compile's
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="torchocc-inductor-")
    high = PRESETS["high"]
    sizes = [(640, 480), (1920, 1080), (3840, 2160)] if not args.quick else [(64, 48), (128, 96)]
    if args.sizes:
        sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    if args.profile:
        profile(sizes[0], args.device)
        return
    if args.memory_only:
        with open(os.path.join(args.out, "bench_speed.json")) as f:
            report = json.load(f)
        report["memory"] = memory_rows(sizes, args.device)
        write(report, args.out)
        return
    min_time = 1.0 if not args.quick else 0.1
    rows = []

    def record(label, width, height, batch, dtype, mode, fn, samples):
        t = time_it(fn, min_time)
        row = {"label": label, "size": f"{width}x{height}", "batch": batch, "dtype": str(dtype).replace("torch.", ""),
               "mode": mode, **t, "samples_per_s": samples / t["median_s"]}
        rows.append(row)
        print(f"{label:10s} {width}x{height} b{batch} {row['dtype']:8s} {mode:8s} {t['median_s'] * 1000:9.1f} ms "
              f"{row['samples_per_s'] / 1e6:8.1f} Msamples/s", flush=True)
        return row

    for width, height in sizes:
        big = width * height > 1920 * 1080
        combos = [(1, torch.float32)] if big else [(1, torch.float32), (1, torch.float16), (4, torch.float32)]
        for batch, dtype in combos:
            depth, normal, k = scene_inputs(width, height, batch, dtype, args.device)
            samples = batch * width * height * high["slices"] * high["steps"] * 2
            module = torchocc.GTAO.preset("high")
            floor = record("floor", width, height, batch, dtype, "eager", lambda: gather_floor(depth, high["slices"], high["steps"]), samples)
            eager = record("gtao", width, height, batch, dtype, "eager", lambda: module(depth, normal, k), samples)
            eager["fraction_of_floor"] = eager["samples_per_s"] / floor["samples_per_s"]
            if args.compile and (width, height) == sizes[0] and batch == 1 and dtype == torch.float32:
                compiled_fn = torch.compile(module, fullgraph=True, dynamic=False)
                compiled_floor = torch.compile(gather_floor, fullgraph=True, dynamic=False)
                start = time.perf_counter()
                compiled_fn(depth, normal, k)
                compile_s = time.perf_counter() - start
                compiled_floor(depth, high["slices"], high["steps"])
                cfloor = record("floor", width, height, batch, dtype, "compiled",
                                lambda: compiled_floor(depth, high["slices"], high["steps"]), samples)
                comp = record("gtao", width, height, batch, dtype, "compiled", lambda: compiled_fn(depth, normal, k), samples)
                comp["fraction_of_floor"] = comp["samples_per_s"] / cfloor["samples_per_s"]
                comp["fraction_of_eager_floor"] = comp["samples_per_s"] / floor["samples_per_s"]
                comp["compile_s"] = compile_s
                print(f"compiling took {compile_s:.1f} s", flush=True)

    # cost against slices x steps (640x480 or the smallest size)
    width, height = sizes[0]
    depth, normal, k = scene_inputs(width, height, 1, torch.float32, args.device)
    scaling = []
    for slices, steps in ((1, 4), (2, 4), (4, 4), (4, 8), (4, 16)):
        t = time_it(lambda: torchocc.gtao(depth, normal, k, slices=slices, steps=steps), min_time)
        scaling.append({"slices": slices, "steps": steps, "median_s": t["median_s"]})
        print(f"scaling {slices}x{steps}: {t['median_s'] * 1000:.1f} ms", flush=True)

    memory = memory_rows(sizes, args.device)

    report = {
        "command": "python scripts/bench_speed.py " + ("--quick " if args.quick else "") + ("--compile " if args.compile else "")
                   + (f"--device {args.device} " if args.device != "cpu" else "") + (f"--sizes {args.sizes} " if args.sizes else "")
                   + f"--out {args.out}",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__,
                    "device": args.device + (f" ({torch.cuda.get_device_name()})" if args.device.startswith("cuda") else "")},
        "preset": "high", "rows": rows, "scaling": scaling, "memory": memory,
    }
    write(report, args.out)


def profile(size, device: str) -> None:
    """Where the time of one "high" call goes, by operator (self time; the setup of the per-pixel
    slice geometry shows as the many small elementwise calls, the texture reads as grid_sampler_2d)."""
    from torch.profiler import profile as run_profiler

    depth, normal, k = scene_inputs(size[0], size[1], 1, torch.float32, device)
    module = torchocc.GTAO.preset("high")
    module(depth, normal, k)  # warm-up
    with run_profiler() as prof:
        module(depth, normal, k)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))


def memory_rows(sizes, device: str = "cpu") -> list:
    """Peak memory of the "high" preset's 4 slices at 8 and 32 steps, in the default blocks; the
    whole image at once (chunk_samples=0) only at the smallest size, for contrast (at 4K it would
    need tens of GB)."""
    rows = []
    for width, height in sizes:
        for steps in (8, 32):
            for chunk in (CHUNK_SAMPLES, 0) if (width, height) == sizes[0] else (CHUNK_SAMPLES,):
                out = subprocess.run([sys.executable, __file__, "--memory-probe", str(width), str(height), "4", str(steps), str(chunk),
                                      "--device", device],
                                     capture_output=True, text=True, check=True)
                mb = json.loads(out.stdout.strip().splitlines()[-1])["peak_extra_mb"]
                rows.append({"size": f"{width}x{height}", "slices": 4, "steps": steps, "chunk_samples": chunk, "peak_extra_mb": mb})
                print(f"memory {width}x{height} 4x{steps} chunk {chunk}: {mb:.0f} MB", flush=True)
    return rows


def write(report: dict, out_dir: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "bench_speed.json"), "w") as f:
        json.dump(report, f, indent=2)
    md = markdown(report)
    with open(os.path.join(out_dir, "bench_speed.md"), "w") as f:
        f.write(md)
    print(md)


def markdown(r: dict) -> str:
    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, "
             f"torch {r['machine']['torch']}, device {r['machine']['device']}; GTAO preset \"high\" (4 slices x 8 steps).", "",
             "| what | size | batch | dtype | mode | median | IQR | Msamples/s | fraction of floor (same mode) | "
             "fraction of eager floor |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        frac = f"{row['fraction_of_floor']:.3f}" if "fraction_of_floor" in row else ""
        eager_frac = f"{row['fraction_of_eager_floor']:.3f}" if "fraction_of_eager_floor" in row else frac
        lines.append(f"| {row['label']} | {row['size']} | {row['batch']} | {row['dtype']} | {row['mode']} | "
                     f"{row['median_s'] * 1000:.1f} ms | {row['iqr_s'] * 1000:.1f} ms | {row['samples_per_s'] / 1e6:.1f} | "
                     f"{frac} | {eager_frac} |")
    lines += [f"\nCompiling (first call of torch.compile(fullgraph=True), empty inductor cache) at {row['size']}: "
              f"{row['compile_s']:.0f} s."
              for row in r["rows"] if "compile_s" in row]
    lines += ["", "| slices x steps | median |", "|---|---|"]
    lines += [f"| {s['slices']} x {s['steps']} | {s['median_s'] * 1000:.1f} ms |" for s in r["scaling"]]
    lines += ["", "| size | slices x steps | rows in chunks | peak extra memory |", "|---|---|---|---|"]
    lines += [f"| {m['size']} | {m['slices']} x {m['steps']} | {'blocks of ' + str(m['chunk_samples']) if m.get('chunk_samples') else 'whole image'} | "
              f"{m['peak_extra_mb']:.0f} MB |" for m in r["memory"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
