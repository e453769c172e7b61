"""GTAO throughput against gather floors measured in the same process, compile time, and memory.

    python scripts/bench_speed.py --out docs/results            # ~10 min on 2 cores
    python scripts/bench_speed.py --quick --out /tmp/bench       # smoke run
    python scripts/bench_speed.py --device cuda --out docs/results/cuda   # on a GPU
    python scripts/bench_speed.py --profile --sizes 1920x1080    # where the time goes, by operator
    python scripts/bench_speed.py --sections --sizes 1920x1080   # ... by stage of gtao

Throughput is in depth samples per second: B*H*W*slices*steps*2 (each sample is one depth read,
bilinear in 1/z). Rows, for the "high" preset's slices x steps with fixed slice directions
(the scan; the preset as it runs, with its R2 noise and 4x4 filter, and the filter alone have
rows of their own at the first size):

* ``gtao`` in three modes, for the horizon and the bitmask model: ``kernel`` (``backend="kernel"``,
  the default where Dr.Jit runs: the per-pixel kernel of docs/kernel.md), ``torch`` (the tensor-op
  reference path, eager) and ``compile=True`` (the torch path through torch.compile);
* two floors of the same sample count: ``floor`` does the same reads along each slice direction
  and step offset (the index arithmetic included) and nothing else; ``sequential gather`` reads
  that many values at consecutive addresses (the memory system's best case). Both eager and
  compiled, in the same process.

The first compile=True call runs in a fresh inductor cache (a cold compile); a second resolution
is then timed from its first call, and the number of compiled graphs is checked not to grow. The
kernel's cold first call runs in a fresh process with an empty Dr.Jit cache; its first call at each
size in this process is recorded too.
Timing: torch.utils.benchmark (median of blocked_autorange). Peak memory: the resident-set
growth of a fresh subprocess running one call (CPU; freed memory handed back first, see
_release_freed_memory), or the caching allocator's peak (CUDA).
Writes bench_speed.json and bench_speed.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from typing import Optional

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch
import torch.utils.benchmark as tb

import torchocc
from torchocc import _kernel
from torchocc.evaluation import machine, synthetic_inputs, write_report
from torchocc.gtao import CHUNK_SAMPLES, PRESETS
from torchocc.resample import tile_filter


def scene_inputs(width: int, height: int, batch: int, dtype, device: str = "cpu"):
    """A plane with boxes in front (analytic, no renderer needed), ``batch`` copies, on ``device``."""
    depth, normal, k, _ = synthetic_inputs(width, height, batch, dtype, device)
    return depth, normal, k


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


def sequential_gather(depth: torch.Tensor, count: int, index: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``count`` reads of the depth at consecutive addresses (wrapping at its end), gathered by index
    and summed. Eager: in passes over the buffer with a precomputed ``index`` (``arange`` of its size,
    built once outside the timed call), so the reads, not the index arithmetic, are measured."""
    flat = depth.reshape(-1)
    n = flat.numel()
    index = torch.arange(n, device=depth.device) if index is None else index
    total = flat.new_zeros((), dtype=torch.float64)
    for start in range(0, count, n):
        total = total + flat[index[: min(n, count - start)]].sum(dtype=torch.float64)
    return total


def sequential_gather_fused(depth: torch.Tensor, count: int) -> torch.Tensor:
    """The same reads written for ``torch.compile``, which fuses the index into the gather loop."""
    flat = depth.reshape(-1)
    return flat[torch.arange(count, device=depth.device) % flat.numel()].sum(dtype=torch.float64)


def ao_and_specular(depth, normal, k, options: dict):
    """The AO with its slice record, then GTSO from the slices (what a renderer that wants both runs)."""
    result = torchocc.gtao(depth, normal, k, return_slices=True, **options)
    roughness = torch.full_like(depth, 0.3)
    bent = normal if result.bent_normal is None else result.bent_normal  # (the bitmask method reads the slices)
    return torchocc.gtso(result.visibility, bent, normal, roughness, depth, k, method="bitmask", slices=result.slices)


def cold_kernel_call(width: int, height: int) -> float:
    """Seconds of the first kernel call ("high", 4 x 8) in a fresh process whose kernel cache is
    empty (Dr.Jit keeps its cache under $HOME): tracing and compiling included, not the imports."""
    code = ("import time, torch, torchocc\n"
            "from torchocc.evaluation import synthetic_inputs\n"
            f"d, n, k, _ = synthetic_inputs({width}, {height}, 1, torch.float32, 'cpu')\n"
            "torchocc.gtao(*synthetic_inputs(16, 16)[:3], backend='torch')  # torch's own first-call costs\n"
            "start = time.perf_counter()\n"
            "torchocc.gtao(d, n, k, backend='kernel', slices=4, steps=8)\n"
            "print(time.perf_counter() - start)\n")
    env = dict(os.environ, HOME=tempfile.mkdtemp(prefix="torchocc-drjit-home-"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return float(out.stdout.strip().splitlines()[-1])


def time_it(fn, min_run_time: float) -> dict:
    m = tb.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads()).blocked_autorange(min_run_time=min_run_time)
    return {"median_s": m.median, "iqr_s": m.iqr, "runs": len(m.times)}


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


# The kernel's rows run with glibc's mmap threshold fixed at 128 KiB: every block that size or
# larger is its own mapping, returned when freed, so the figure is the peak of what the call holds
# (three probes agree to 0.1 MB). The default allocator adds heap fragmentation on top, which moves
# from run to run (the same kernel call read 246-459 MB in six probes). The torch path's rows keep
# the default allocator: its thousands of chunk-sized temporaries, each a fresh mapping, would take
# tens of minutes in page faults.
FIXED_THRESHOLD = {"MALLOC_MMAP_THRESHOLD_": "131072"}


def _release_freed_memory() -> None:
    """Hand the pages that earlier calls freed back to the system (glibc's ``malloc_trim``) before
    the measured call, so that fewer of the pages it uses are already resident. This does not make
    the default allocator's figure repeatable (heap fragmentation still moves it: 246-459 MB in six
    probes of one kernel call); FIXED_THRESHOLD does that for the kernel's rows."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name:
        try:
            ctypes.CDLL(name).malloc_trim(0)
        except (OSError, AttributeError):  # not glibc
            pass


def memory_probe(width: int, height: int, slices: int, steps: int, chunk: int, occlusion: str, mode: str,
                 device: str = "cpu") -> None:
    """Peak memory growth of one GTAO call. CPU: the resident-set high-water mark, reset (Linux
    /proc/self/clear_refs) after the inputs exist (and, compiled, after a first call that
    compiles), so only the call's own allocations count. CUDA: the caching allocator's peak above
    what was allocated before the call."""
    depth, normal, k, _ = synthetic_inputs(width, height, 1, torch.float32, device)
    torch.set_grad_enabled(False)
    compiled = mode == "compile=True"
    backend = "kernel" if mode in ("kernel", "preset") else "torch"
    # "preset": the "high" preset as it runs (its noise and 4x4 filter), in the kernel
    extra = {k_: v for k_, v in PRESETS["high"].items() if k_ not in ("slices", "steps")} if mode == "preset" else {}

    def call():
        torchocc.gtao(depth, normal, k, slices=slices, steps=steps, chunk_samples=chunk, occlusion=occlusion, compile=compiled,
                      backend=backend, **extra)

    small = synthetic_inputs(16, 16, 1, torch.float32, device)[:3]  # (a crop would not match the intrinsics)
    torchocc.gtao(*small, occlusion=occlusion, compile=compiled, backend=backend)  # warm up
    if compiled or backend == "kernel":
        call()
    if backend == "kernel":  # Dr.Jit pools freed memory: release it, so that the call's own allocations count
        _kernel._drjit().flush_malloc_cache()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        call()
        torch.cuda.synchronize()
        print(json.dumps({"peak_extra_mb": (torch.cuda.max_memory_allocated() - before) / 2**20}))
        return
    _release_freed_memory()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current RSS
    before = _status_kb("VmRSS")
    call()
    peak = _status_kb("VmHWM")
    print(json.dumps({"peak_extra_mb": (peak - before) / 1024.0}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--device", default="cpu", help="e.g. cuda: inputs, timing and peak memory on that device")
    parser.add_argument("--sizes", default=None, help="comma-separated WxH list (default 1920x1080,640x480,3840x2160; "
                        "the first is where the compile time and the bitmask are measured)")
    parser.add_argument("--no-compile", action="store_true", help="skip the compile=True rows")
    parser.add_argument("--profile", action="store_true",
                        help="print torch.profiler's top operators of one 'high' call at the first size, and exit")
    parser.add_argument("--sections", action="store_true",
                        help="print where one call of the 'high' preset as it runs (default backend) spends its time, by "
                        "stage of gtao (input checks, normals, texture, noise, scan, filter), at the first size, and exit")
    parser.add_argument("--memory-only", action="store_true", help="rerun only the memory probes, keeping the timings in --out")
    parser.add_argument("--timings-only", action="store_true",
                        help="rerun only the timings, keeping the memory probes in --out (the report names the run they came from)")
    parser.add_argument("--memory-probe", nargs=7, metavar=("W", "H", "SLICES", "STEPS", "CHUNK", "OCCLUSION", "MODE"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_probe:
        w, h, sl, st, chunk, occlusion, mode = args.memory_probe
        memory_probe(int(w), int(h), int(sl), int(st), int(chunk), occlusion, mode, device=args.device)
        return
    torch.set_grad_enabled(False)
    # a fresh inductor cache, so the recorded compile time is a cold compile's
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="torchocc-inductor-")
    # the estimator's scan at the "high" preset's slices x steps, fixed directions: the
    # throughput rows; the preset as it runs (R2 noise + the 4x4 filter) has rows of its own
    high = dict(slices=PRESETS["high"]["slices"], steps=PRESETS["high"]["steps"], occlusion="horizon")
    sizes = [(1920, 1080), (640, 480), (3840, 2160)] if not args.quick else [(128, 96), (64, 48)]
    if args.sizes:
        sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    if args.profile:
        profile(sizes[0], args.device)
        return
    if args.sections:
        sections(sizes[0], args.device)
        return
    if args.memory_only:
        with open(os.path.join(args.out, "bench_speed.json")) as f:
            report = json.load(f)
        report["memory"] = memory_rows(sizes, args.device, not args.no_compile)
        report["memory_command"] = "python scripts/bench_speed.py --memory-only " + ("--no-compile " if args.no_compile else "") + f"--out {args.out}"
        write(report, args.out)
        return
    kept_memory = None
    if args.timings_only:
        with open(os.path.join(args.out, "bench_speed.json")) as f:
            earlier = json.load(f)
        kept_memory = (earlier["memory"], earlier.get("memory_command", earlier["command"]))
    min_time = 1.0 if not args.quick else 0.1
    compiled = not args.no_compile
    rows, compile_info, kernel_info = [], {}, {}
    kernel_ok = _kernel.unavailable_reason(torch.device(args.device), torch.float32) is None
    if not kernel_ok:
        print(f"kernel rows skipped: {_kernel.unavailable_reason(torch.device(args.device), torch.float32)}", flush=True)

    def record(label, width, height, batch, dtype, mode, fn, samples):
        t = time_it(fn, min_time)
        row = {"label": label, "size": f"{width}x{height}", "batch": batch, "dtype": str(dtype).replace("torch.", ""),
               "mode": mode, **t, "samples_per_s": samples / t["median_s"]}
        rows.append(row)
        print(f"{label:18s} {width}x{height} b{batch} {row['dtype']:8s} {mode:8s} {t['median_s'] * 1000:9.1f} ms "
              f"{row['samples_per_s'] / 1e6:8.1f} Msamples/s", flush=True)
        return row

    def graphs() -> int:
        import torch._dynamo

        return int(torch._dynamo.utils.counters["stats"]["unique_graphs"])

    for index, (width, height) in enumerate(sizes):
        big = width * height > 1920 * 1080
        combos = [(1, torch.float32)] if big else [(1, torch.float32), (1, torch.float16), (4, torch.float32)]
        for batch, dtype in combos:
            depth, normal, k, back = synthetic_inputs(width, height, batch, dtype, args.device)
            samples = batch * width * height * high["slices"] * high["steps"] * 2
            first = index == 0 and batch == 1 and dtype == torch.float32
            floor = record("floor", width, height, batch, dtype, "eager", lambda: gather_floor(depth, high["slices"], high["steps"]), samples)
            seq_index = torch.arange(depth.numel(), device=depth.device)
            sequential = record("sequential gather", width, height, batch, dtype, "eager",
                                lambda: sequential_gather(depth, samples, seq_index), samples)
            eager = record("gtao", width, height, batch, dtype, "torch",
                           lambda: torchocc.gtao(depth, normal, k, backend="torch", **high), samples)
            if kernel_ok and batch == 1 and dtype == torch.float32:
                label = f"{width}x{height}"
                if index == 0:  # a cold compile: a fresh process with an empty kernel cache
                    kernel_info["cold_first_call_s"] = cold_kernel_call(width, height)
                start = time.perf_counter()
                torchocc.gtao(depth, normal, k, backend="kernel", **high)
                kernel_info.setdefault("first_call_s", {})[label] = time.perf_counter() - start
            if kernel_ok:
                kern = record("gtao", width, height, batch, dtype, "kernel",
                              lambda: torchocc.gtao(depth, normal, k, backend="kernel", **high), samples)
                kern["fraction_of_floor"] = kern["samples_per_s"] / floor["samples_per_s"]
                kern["fraction_of_sequential"] = kern["samples_per_s"] / sequential["samples_per_s"]
                kern["speedup_over_eager"] = eager["median_s"] / kern["median_s"]
            eager["fraction_of_floor"] = eager["samples_per_s"] / floor["samples_per_s"]
            eager["fraction_of_sequential"] = eager["samples_per_s"] / sequential["samples_per_s"]
            if compiled and batch == 1 and dtype == torch.float32:
                before = graphs()
                start = time.perf_counter()
                torchocc.gtao(depth, normal, k, compile=True, **high)
                first_call_s = time.perf_counter() - start
                if index == 0:
                    compile_info["cold_compile_s"] = first_call_s
                    compile_info["graphs_after_first_size"] = graphs()
                else:
                    compile_info.setdefault("first_call_s_other_sizes", {})[f"{width}x{height}"] = first_call_s
                    compile_info.setdefault("new_graphs_other_sizes", {})[f"{width}x{height}"] = graphs() - before
                print(f"compile=True first call at {width}x{height}: {first_call_s:.1f} s", flush=True)
                fast = record("gtao", width, height, batch, dtype, "compile=True",
                              lambda: torchocc.gtao(depth, normal, k, compile=True, **high), samples)
                if first:
                    cfloor_fn = torch.compile(gather_floor, fullgraph=True, dynamic=False)
                    cseq_fn = torch.compile(sequential_gather_fused, fullgraph=True, dynamic=False)
                    cfloor_fn(depth, high["slices"], high["steps"])
                    cseq_fn(depth, samples)
                    cfloor = record("floor", width, height, batch, dtype, "compiled",
                                    lambda: cfloor_fn(depth, high["slices"], high["steps"]), samples)
                    cseq = record("sequential gather", width, height, batch, dtype, "compiled", lambda: cseq_fn(depth, samples), samples)
                    fast["fraction_of_floor"] = fast["samples_per_s"] / cfloor["samples_per_s"]
                    fast["fraction_of_sequential"] = fast["samples_per_s"] / cseq["samples_per_s"]
                    fast["speedup_over_eager"] = eager["median_s"] / fast["median_s"]
            if first:
                preset = dict(PRESETS["high"], occlusion="horizon")
                record("high preset (filter)", width, height, batch, dtype, "torch",
                       lambda: torchocc.gtao(depth, normal, k, backend="torch", **preset), samples)
                if kernel_ok:
                    # the scan with the preset's reads (plane reads: docs/kernel.md, "Packed texels"),
                    # fixed directions and no filter, as the "gtao" rows
                    record("gtao, plane reads", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(depth, normal, k, backend="kernel", depth_sampling="plane", **high), samples)
                    record("high preset (filter)", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(depth, normal, k, backend="kernel", **preset), samples)
                    record("high preset + slices + gtso bitmask", width, height, batch, dtype, "kernel",
                           lambda: ao_and_specular(depth, normal, k, dict(preset, backend="kernel")), samples)
                    # the same with the default model (the bitmask), and with the bent normal and the SH transfer
                    default = dict(PRESETS["high"], backend="kernel")
                    record("high preset, bitmask (filter)", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(depth, normal, k, **default), samples)
                    record("high preset, bitmask + slices + gtso bitmask", width, height, batch, dtype, "kernel",
                           lambda: ao_and_specular(depth, normal, k, default), samples)
                    record("high preset, bitmask + bent normal", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(depth, normal, k, bent_normals=True, **default), samples)
                    record("high preset, bitmask + transfer sh2", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(depth, normal, k, transfer="sh2", **default), samples)
                    # the top 40% of the frame off the surfaces (a sky): its pixels march no steps
                    sky = depth.clone()
                    sky[:, :, : int(0.4 * height)] = float("inf")
                    record("high preset, bitmask, 40% sky", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(sky, normal, k, **default), samples)
                    record("high preset (filter), 40% sky", width, height, batch, dtype, "kernel",
                           lambda: torchocc.gtao(sky, normal, k, backend="kernel", **preset), samples)
                if compiled:
                    torchocc.gtao(depth, normal, k, compile=True, **preset)
                    record("high preset (filter)", width, height, batch, dtype, "compile=True",
                           lambda: torchocc.gtao(depth, normal, k, compile=True, **preset), samples)
                # the filter alone: the visibility (1 channel), and with the bent normal and the SH
                # transfer (13), on the torch path and in the kernel
                for channels in (1, 13):
                    values = torch.rand(batch, channels, height, width, dtype=torch.float32, device=depth.device)
                    label = "4x4 filter alone" + ("" if channels == 1 else f", {channels} channels")
                    for backend in ("torch", "kernel") if kernel_ok else ("torch",):
                        record(label, width, height, batch, dtype, backend,
                               lambda: tile_filter(values, depth.float(), normal.float(), size=4, backend=backend), samples)
                paper_rows(record, width, height, args.device, compiled)
                for label, opts in (("gtao bitmask", dict(occlusion="bitmask")),
                                    ("gtao bitmask+layer", dict(occlusion="bitmask", back_depth=back))):
                    record(label, width, height, batch, dtype, "torch",
                           lambda: torchocc.gtao(depth, normal, k, backend="torch", **{**high, **opts}), samples)
                    if kernel_ok:
                        record(label, width, height, batch, dtype, "kernel",
                               lambda: torchocc.gtao(depth, normal, k, backend="kernel", **{**high, **opts}), samples)
                    if compiled:
                        torchocc.gtao(depth, normal, k, compile=True, **{**high, **opts})
                        record(label, width, height, batch, dtype, "compile=True",
                               lambda: torchocc.gtao(depth, normal, k, compile=True, **{**high, **opts}), samples)

    # cost against slices x steps (640x480 or the second size)
    width, height = sizes[1] if len(sizes) > 1 else sizes[0]
    depth, normal, k, _ = synthetic_inputs(width, height, 1, torch.float32, args.device)
    scaling = []
    for slices, steps in ((1, 4), (2, 4), (4, 4), (4, 8), (4, 16)):
        for backend in ("torch", "kernel") if kernel_ok else ("torch",):
            t = time_it(lambda: torchocc.gtao(depth, normal, k, slices=slices, steps=steps, backend=backend,
                                                  occlusion="horizon"), min_time)
            scaling.append({"slices": slices, "steps": steps, "median_s": t["median_s"], "size": f"{width}x{height}",
                            "backend": backend})
            print(f"scaling {slices}x{steps} {backend}: {t['median_s'] * 1000:.1f} ms", flush=True)

    memory = memory_rows(sizes, args.device, compiled) if kept_memory is None else kept_memory[0]

    report = {
        "command": "python scripts/bench_speed.py " + ("--quick " if args.quick else "") + ("--no-compile " if args.no_compile else "")
                   + ("--timings-only " if args.timings_only else "")
                   + (f"--device {args.device} " if args.device != "cpu" else "") + (f"--sizes {args.sizes} " if args.sizes else "")
                   + f"--out {args.out}",
        "machine": machine(args.device),
        "preset": "high", "rows": rows, "compile": compile_info, "kernel": kernel_info, "scaling": scaling, "memory": memory,
    }
    if kept_memory is not None:
        report["memory_command"] = kept_memory[1]
    write(report, args.out)


def paper_rows(record, width: int, height: int, device: str, compiled: bool) -> None:
    """The paper's production path at ``width x height``: its GTAO pass (1 slice x 6 steps per
    side with the paper's noise, at half resolution), and the whole pipeline (half resolution,
    4x4 filter, temporal reprojection, upsample), eager and with compile=True (GTAO compiled)."""
    from torchocc import GBuffer, OcclusionPipeline, PipelineConfig

    paper = PRESETS["paper"]
    half = synthetic_inputs(width // 2, height // 2, 1, torch.float32, device)
    samples = (width // 2) * (height // 2) * paper["slices"] * paper["steps"] * 2
    for mode in ("eager", "compile=True") if compiled else ("eager",):
        fn = lambda: torchocc.gtao(*half[:3], compile=mode != "eager", **paper)  # noqa: E731
        fn()
        record("paper gtao (1/2 res)", width, height, 1, torch.float32, mode, fn, samples)
    try:
        import kornia  # noqa: F401  (the temporal stage reprojects with kornia)
    except ImportError:
        print("kornia not installed: the paper pipeline is not timed", flush=True)
        return
    depth, normal, k, _ = synthetic_inputs(width, height, 1, torch.float32, device)
    pose = torch.eye(4, device=device).unsqueeze(0)
    gbuffer = GBuffer(depth=depth, normal=normal, intrinsics=k, world_from_view=pose)
    for mode in ("eager", "compile=True") if compiled else ("eager",):
        cfg = PipelineConfig.paper(gtao=dict(paper, compile=mode != "eager"), outputs=("visibility",))
        pipe = OcclusionPipeline(cfg)
        pipe(gbuffer)
        record("paper pipeline", width, height, 1, torch.float32, mode, lambda: pipe(gbuffer), samples)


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


def sections(size, device: str, calls: int = 3) -> None:
    """Seconds per stage of the "high" preset's gtao call, each stage timed around the function
    gtao calls for it (the rest is option handling and small tensor work), for ``calls`` calls
    after a warm-up."""
    import functools
    import importlib

    gtao_module = importlib.import_module("torchocc.gtao")
    stages = {"check_frame": "input checks", "prepare_normals": "normals", "build_texture": "1/z texture",
              "_noise": "noise", "_scan_image": "scan", "_spatial_filter": "4x4 filter"}
    spent: dict = {}
    for name in stages:
        original = getattr(gtao_module, name)

        def timed_stage(*a, _f=original, _n=name, **kw):
            start = time.perf_counter()
            out = _f(*a, **kw)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            spent[_n] = spent.get(_n, 0.0) + time.perf_counter() - start
            return out

        setattr(gtao_module, name, functools.wraps(original)(timed_stage))
    depth, normal, k = scene_inputs(size[0], size[1], 1, torch.float32, device)
    preset = dict(PRESETS["high"], occlusion="horizon")
    torchocc.gtao(depth, normal, k, **preset)
    for call in range(calls):
        spent.clear()
        start = time.perf_counter()
        torchocc.gtao(depth, normal, k, **preset)
        total = time.perf_counter() - start
        print(f"call {call + 1} at {size[0]}x{size[1]}: " + ", ".join(f"{label} {spent.get(name, 0.0) * 1000:.0f} ms"
                                                                      for name, label in stages.items())
              + f"; total {total * 1000:.0f} ms", flush=True)


def memory_rows(sizes, device: str = "cpu", compiled: bool = True) -> list:
    """Peak memory of the "high" and "ultra" presets' slices x steps (compiled: "high" only), in the
    default blocks, at the largest size, for each model and mode; the whole image at once
    (chunk_samples=0) at the smallest size, for contrast (at 4K it would need tens of GB)."""
    rows = []
    largest = max(sizes, key=lambda s: s[0] * s[1])
    smallest = min(sizes, key=lambda s: s[0] * s[1])
    shapes = [(PRESETS[p]["slices"], PRESETS[p]["steps"]) for p in ("high", "ultra")]
    # compiled at "high" only: the compiled scan unrolls its steps, so every step count is a new
    # graph that takes minutes to compile (the eager rows show what the step count does)
    kernel = ("kernel",) if _kernel.unavailable_reason(torch.device(device), torch.float32) is None else ()
    runs = [(largest, shape, CHUNK_SAMPLES, occlusion, mode) for shape in shapes for occlusion in ("horizon", "bitmask")
            for mode in (("torch", "compile=True") if compiled and shape == shapes[0] else ("torch",)) + kernel]
    runs += [(largest, shapes[0], CHUNK_SAMPLES, occlusion, "preset") for occlusion in ("horizon", "bitmask") if kernel]
    runs += [(smallest, shapes[0], 0, "horizon", "torch"), (smallest, shapes[0], CHUNK_SAMPLES, "horizon", "torch")]
    for (width, height), (slices, steps), chunk, occlusion, mode in runs:
        out = subprocess.run([sys.executable, __file__, "--memory-probe", str(width), str(height), str(slices), str(steps),
                              str(chunk), occlusion, mode, "--device", device], capture_output=True, text=True, check=True,
                             env={**os.environ, **(FIXED_THRESHOLD if mode in ("kernel", "preset") else {})})
        mb = json.loads(out.stdout.strip().splitlines()[-1])["peak_extra_mb"]
        rows.append({"size": f"{width}x{height}", "slices": slices, "steps": steps, "chunk_samples": chunk,
                     "occlusion": occlusion, "mode": mode, "peak_extra_mb": mb,
                     "allocator": "mmap threshold fixed" if mode in ("kernel", "preset") else "default"})
        print(f"memory {width}x{height} {slices}x{steps} {occlusion} {mode} chunk {chunk}: {mb:.0f} MB", flush=True)
    return rows


def write(report: dict, out_dir: str) -> None:
    write_report(out_dir, "bench_speed", report, markdown(report))


def markdown(r: dict) -> str:
    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, "
             f"torch {r['machine']['torch']}, device {r['machine']['device']}; GTAO at the \"high\" preset's "
             f"{PRESETS['high']['slices']} slices x {PRESETS['high']['steps']} steps, "
             "fixed directions (the 'high preset (filter)' rows: the preset as it runs, noise and 4x4 filter).", "",
             "| what | size | batch | dtype | mode | median | IQR | Msamples/s | fraction of floor (same mode) | "
             "fraction of sequential gather (same mode) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        frac = f"{row['fraction_of_floor']:.3f}" if "fraction_of_floor" in row else ""
        seq = f"{row['fraction_of_sequential']:.3f}" if "fraction_of_sequential" in row else ""
        lines.append(f"| {row['label']} | {row['size']} | {row['batch']} | {row['dtype']} | {row['mode']} | "
                     f"{row['median_s'] * 1000:.1f} ms | {row['iqr_s'] * 1000:.1f} ms | {row['samples_per_s'] / 1e6:.1f} | "
                     f"{frac} | {seq} |")
    c = r.get("compile") or {}
    if c:
        lines += ["", f"compile=True: cold compile (first call, fresh inductor cache) {c['cold_compile_s']:.0f} s at "
                  f"{r['rows'][0]['size']}; graphs compiled then: {c['graphs_after_first_size']}."]
        for size, seconds in c.get("first_call_s_other_sizes", {}).items():
            lines.append(f"First call at {size}: {seconds:.1f} s, new graphs: {c['new_graphs_other_sizes'][size]}.")
    kern = r.get("kernel") or {}
    if kern:
        lines += ["", f"backend=\"kernel\": first call in a fresh process with an empty kernel cache (tracing, compiling "
                  f"and importing Dr.Jit) {kern['cold_first_call_s']:.1f} s at {r['rows'][0]['size']}; first call in this "
                  "process at each size (the kernel compiled or found in the cache): "
                  + ", ".join(f"{size} {sec:.2f} s" for size, sec in kern.get("first_call_s", {}).items()) + "."]
    lines += ["", "| slices x steps | backend | median |", "|---|---|---|"]
    lines += [f"| {s['slices']} x {s['steps']} ({s.get('size', '')}) | {s.get('backend', 'torch')} | {s['median_s'] * 1000:.1f} ms |"
              for s in r["scaling"]]
    if r.get("memory_command"):
        lines += ["", f"Peak memory from `{r['memory_command']}`:"]
    lines += ["", "| size | model | mode | slices x steps | rows in chunks | peak extra memory | allocator |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {m['size']} | {m.get('occlusion', 'horizon')} | {m.get('mode', 'eager')} | {m['slices']} x {m['steps']} | "
              f"{'blocks of ' + str(m['chunk_samples']) if m.get('chunk_samples') else 'whole image'} | {m['peak_extra_mb']:.0f} MB | "
              f"{m.get('allocator', 'default')} |" for m in r["memory"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
