"""Lit frames against the path-traced frame: every built-in scene x every procedural light x every
occlusion mode of ``DeferredShading``.

    python scripts/shading_report.py --out docs/results --figure docs/shading.png   # ~7 min on 2 cores
    python scripts/shading_report.py --quick --out out/shading                       # smoke run
    python scripts/shading_report.py --from-json docs/results/shading_report.json --cost-only --out docs/results
    python scripts/shading_report.py --figure docs/shading.png --figure-only                           # the figure alone

Per scene (128 x 96, radius 1 for the estimator and the rays alike) and light (``white``, ``sky``,
``sky_sun``, ``studio``), the truth is ``raytraced_shading`` (256 rays per pixel for the diffuse
and for the specular part; direct lighting from the environment, no interreflections: the
quantity the occlusion modes estimate). Each mode is fed twice:

* ``GTAO``: the default estimator at the "high" preset (``transfer="sh2"``, bent normals, slices);
* ``traced``: the ray-traced AO, bent normal, SH transfer and specular occlusion of the same
  rays' kind (the mode's own floor: the error that is left with perfect visibility).

The SH transfer is also scored with bands 0..3 (``transfer="sh3"``, the rows ``diffuse=sh3``), fed
both ways.

Metrics over the pixels where the G-buffer and the mesh agree: MAE relative to the true frame's
mean radiance, of the diffuse part, the specular part and the total; HDR-FLIP of the total. The
specular modes are also scored over the pixels of roughness <= 0.5. Also: the estimator's SH
transfer against the traced one (relative error next to the AO's), the cost of the transfer and
of the shading at 1920 x 1080, and a figure of lit frames. Writes shading_report.json / .md.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import GBuffer, scenes, shading
from torchocc.evaluation import machine, write_report
from torchocc.gtao import PRESETS
from torchocc.io import tonemap
from torchocc.metrics import hdr_flip
from torchocc.reference import (
    comparison_mask,
    raytraced_ao,
    raytraced_shading,
    raytraced_specular_occlusion,
    raytraced_transfer,
)

RADIUS = 1.0
LIGHTS = shading.PROCEDURAL_LIGHTS
DIFFUSE = shading.DIFFUSE_MODES
SPECULAR = ("none", "lagarde", "cone_lobe", "bitmask")
DEFAULT = ("sh_transfer", "bitmask")  # DeferredShading()'s


def _estimate(g: GBuffer, preset: str, transfer: str = "sh2"):
    return torchocc.gtao(g.depth, g.normal, g.intrinsics, **dict(PRESETS[preset], radius=RADIUS), bent_normals=True,
                         transfer=transfer, return_slices=True)


def _traced(geo, g: GBuffer, spp: int):
    """The traced visibility with the transfer of bands 0..2 and, as a second result, of bands 0..3
    (the same rays: the first nine coefficients are the same numbers)."""
    ao, bent = raytraced_ao(geo, g, radius=RADIUS, spp=spp, return_bent_normal=True, progress=False)
    transfer = raytraced_transfer(geo, g, radius=RADIUS, spp=spp, order=3)
    so = raytraced_specular_occlusion(geo, g, radius=RADIUS, spp=spp)
    return (torchocc.GTAOResult(ao, bent, None, transfer[:, :9].contiguous()), so,
            torchocc.GTAOResult(ao, bent, None, transfer))


def _rel(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor, scale: float) -> float:
    m = mask.expand_as(a)
    return float((a - b).abs()[m].mean()) / scale if bool(m.any()) else math.nan


def _scene(name: str, width: int, height: int, spp: int, preset: str, flip: bool) -> dict:
    g, geo = scenes.render(name, width, height)
    mask = comparison_mask(geo, g)
    smooth = mask & (g.roughness <= 0.5)
    lights = [shading.EnvironmentLight.procedural(n) for n in LIGHTS]
    t0 = time.perf_counter()
    truths = raytraced_shading(geo, g, lights, radius=RADIUS, spp=spp)
    traced, traced_so, traced3 = _traced(geo, g, spp)
    trace_s = time.perf_counter() - t0
    est = _estimate(g, preset)
    est3 = _estimate(g, preset, "sh3")
    # the estimator's transfer against the traced one: each coefficient's MAE, next to band 0's
    # (pi Y_0 times the AO's MAE)
    m1 = mask[:, 0]
    band = [float((est.transfer[:, i] - traced.transfer[:, i]).abs()[m1].mean()) for i in range(9)]
    band3 = [float((est3.transfer[:, i] - traced3.transfer[:, i]).abs()[m1].mean()) for i in range(9, 16)]
    ao_err = float((est.visibility - traced.visibility).abs()[mask].mean())
    occluded = float((traced.visibility < 0.99)[mask].double().mean())
    out = {"trace_s": trace_s, "pixels": int(mask.sum()), "transfer_mae": band, "transfer3_mae": band3, "ao_mae": ao_err,
           "occluded_share": occluded,
            "transfer_ratio": statistics.mean(band) / max(band[0], 1e-12),
           "lights": {}}
    for light, truth in zip(lights, truths):
        scale = float(truth["radiance"][mask.expand(-1, 3, -1, -1)].mean())
        rows = {}

        def score(key, frame, parts=("diffuse", "specular", "radiance"), truth=truth, scale=scale, rows=rows):
            row = {p: _rel(getattr(frame, p), truth[p], mask, scale) for p in parts}
            row["specular_smooth"] = _rel(frame.specular, truth["specular"], smooth, scale)
            row["radiance_smooth"] = _rel(frame.radiance, truth["radiance"], smooth, scale)
            if flip:
                row["hdr_flip"] = hdr_flip(frame.radiance, truth["radiance"], mask)
            rows[key] = row

        for mode in DIFFUSE:
            score(f"diffuse={mode} GTAO", shading.DeferredShading(mode, DEFAULT[1])(g, light, est))
            score(f"diffuse={mode} traced", shading.DeferredShading(mode, "none")(g, light, traced, specular_occlusion=traced_so))
        score("diffuse=sh3 GTAO", shading.DeferredShading("sh_transfer", DEFAULT[1])(g, light, est3))
        score("diffuse=sh3 traced", shading.DeferredShading("sh_transfer", "none")(g, light, traced3, specular_occlusion=traced_so))
        for mode in SPECULAR:
            score(f"specular={mode} GTAO", shading.DeferredShading(DEFAULT[0], mode)(g, light, est))
        score("specular=traced", shading.DeferredShading(DEFAULT[0], "none")(g, light, est, specular_occlusion=traced_so))
        score("unoccluded", shading.DeferredShading("none", "none")(g, light, est))
        out["lights"][light.name] = {"frame_mean": scale, "rows": rows}
    return out


def _cost(repeats: int = 5) -> dict:
    """The transfer's share of the GTAO pass and the shading's time at 1920 x 1080 (table scene):
    the best of ``repeats`` rounds, each round calling every measured function once in turn (this
    machine's speed drifts over seconds; calls measured in blocks would compare different moments)."""
    g, _ = scenes.render("table", 1920, 1080)
    light = shading.EnvironmentLight.procedural("sky_sun")
    light.prefiltered()
    opts = dict(PRESETS["high"], radius=RADIUS)
    est = torchocc.gtao(g.depth, g.normal, g.intrinsics, **opts, transfer="sh2", bent_normals=True)
    est3 = torchocc.gtao(g.depth, g.normal, g.intrinsics, **opts, transfer="sh3", bent_normals=True)
    so = torch.ones_like(g.depth)
    calls = {
        "gtao_ms": lambda: torchocc.gtao(g.depth, g.normal, g.intrinsics, **opts),
        "gtao_transfer_ms": lambda: torchocc.gtao(g.depth, g.normal, g.intrinsics, **opts, transfer="sh2"),
        "gtao_transfer3_ms": lambda: torchocc.gtao(g.depth, g.normal, g.intrinsics, **opts, transfer="sh3"),
        "shading_sh_transfer_ms": lambda: shading.DeferredShading("sh_transfer", "none")(g, light, est, specular_occlusion=so),
        "shading_ao_ms": lambda: shading.DeferredShading("ao", "none")(g, light, est, specular_occlusion=so),
        "shading_sh3_ms": lambda: shading.DeferredShading("sh_transfer", "none")(g, light, est3, specular_occlusion=so),
    }
    times = {name: [] for name in calls}
    for fn in calls.values():  # warm-up
        fn()
    for _ in range(repeats):
        for name, fn in calls.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    best = {name: min(ts) * 1e3 for name, ts in times.items()}
    return {**best, "transfer_share": best["gtao_transfer_ms"] / best["gtao_ms"] - 1.0,
            "transfer3_share": best["gtao_transfer3_ms"] / best["gtao_ms"] - 1.0, "size": "1920x1080", "rounds": repeats}


def _figure(path: str, names, light_name: str, width: int, height: int, spp: int, preset: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    light = shading.EnvironmentLight.procedural(light_name)
    cols = ("path traced", "no occlusion", "scalar AO", "SH transfer", "SH transfer + GTSO", "bands 0..3 + GTSO")
    fig, axes = plt.subplots(len(names), len(cols), figsize=(2.6 * len(cols), 2.1 * len(names) + 0.3), squeeze=False)
    for r, name in enumerate(names):
        g, geo = scenes.render(name, width, height)
        mask = comparison_mask(geo, g)
        truth = raytraced_shading(geo, g, light, radius=RADIUS, spp=spp)["radiance"]
        est = _estimate(g, preset)
        est3 = _estimate(g, preset, "sh3")
        frames = [truth,
                  shading.DeferredShading("none", "none")(g, light, est).radiance,
                  shading.DeferredShading("ao", "none")(g, light, est).radiance,
                  shading.DeferredShading("sh_transfer", "none")(g, light, est).radiance,
                  shading.DeferredShading("sh_transfer", "bitmask")(g, light, est).radiance,
                  shading.DeferredShading("sh_transfer", "bitmask")(g, light, est3).radiance]
        scale = float(truth[mask.expand(-1, 3, -1, -1)].mean())
        exposure = 0.6 / scale
        for c, (title, frame) in enumerate(zip(cols, frames)):
            ax = axes[r][c]
            ax.imshow(tonemap(frame[0], exposure), interpolation="nearest")
            err = _rel(frame, truth, mask, scale) if c else None
            ax.set_title(title if err is None else f"{title}\nMAE {err:.3f} of the mean", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r][0].set_ylabel(name, fontsize=9)
    fig.suptitle(f"light '{light_name}', radius {RADIUS:g}, GTAO preset '{preset}' (the default model)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


def _markdown(result: dict) -> str:
    scenes_ = result["scenes"]
    lines = ["# Lit frames against the path-traced frame", "",
             f"`python scripts/shading_report.py --out docs/results --figure docs/shading.png` "
             f"({result['machine']['threads']} threads, torch {result['machine']['torch']}, CPU). "
             f"{result['size']}, radius {RADIUS:g}, {result['spp']} rays per pixel and part, GTAO preset "
             f"'{result['preset']}' (default model). Errors: MAE of the radiance over the frame's mean "
             "(surface pixels where G-buffer and mesh agree); the truth is direct lighting from the "
             "environment (no interreflections).", ""]
    for light in LIGHTS:
        lines += [f"## Light `{light}`", "",
                  "| scene | frame mean | unoccluded | AO | AO + multibounce | bent normal | SH transfer | SH transfer (traced) "
                  "| SH3 transfer | SH3 (traced) | default total | default HDR-FLIP | unoccluded HDR-FLIP |", "|---|" + "---|" * 12]
        for name, s in scenes_.items():
            d = s["lights"][light]
            rows = d["rows"]

            def v(key, part="diffuse", rows=rows):
                return f"{rows[key][part]:.3f}"

            fl = rows[f"diffuse={DEFAULT[0]} GTAO"].get("hdr_flip", math.nan)
            fu = rows["unoccluded"].get("hdr_flip", math.nan)
            lines.append(f"| {name} | {d['frame_mean']:.2f} | {v('diffuse=none GTAO')} | {v('diffuse=ao GTAO')} | "
                         f"{v('diffuse=multibounce GTAO')} | {v('diffuse=bent_normal GTAO')} | {v('diffuse=sh_transfer GTAO')} | "
                         f"{v('diffuse=sh_transfer traced')} | {v('diffuse=sh3 GTAO')} | {v('diffuse=sh3 traced')} | "
                         f"{v('diffuse=sh_transfer GTAO', 'radiance')} | {fl:.3f} | {fu:.3f} |")
        lines += ["", "Diffuse part by mode (GTAO-fed; the traced columns are the same mode fed by ray-traced visibility); "
                  "SH3: the transfer of bands 0..3 (`transfer=\"sh3\"`); 'default total' is the whole frame of "
                  "`DeferredShading()` (SH transfer of bands 0..2 + GTSO bitmask).", ""]
    lines += ["## Specular occlusion (total frame, pixels of roughness <= 0.5)", "",
              "| scene | light | none | lagarde | cone_lobe | bitmask | traced SO |", "|---|---|---|---|---|---|---|"]
    for name, s in scenes_.items():
        for light in LIGHTS:
            rows = s["lights"][light]["rows"]
            vals = [rows[f"specular={m} GTAO"]["radiance_smooth"] for m in SPECULAR] + [rows["specular=traced"]["radiance_smooth"]]
            lines.append(f"| {name} | {light} | " + " | ".join(f"{x:.4f}" for x in vals) + " |")
    lines += ["", "## The estimator's SH transfer against the traced transfer", "",
              "| scene | AO MAE | T_0 MAE | T_1..T_3 MAE | T_4..T_8 MAE | T_9..T_15 MAE (sh3) | mean over the 9 / T_0 |",
              "|---|---|---|---|---|---|---|"]
    for name, s in scenes_.items():
        b = s["transfer_mae"]
        b3 = s.get("transfer3_mae")
        lines.append(f"| {name} | {s['ao_mae']:.4f} | {b[0]:.4f} | {statistics.mean(b[1:4]):.4f} | "
                     f"{statistics.mean(b[4:]):.4f} | {statistics.mean(b3) if b3 else math.nan:.4f} | {s['transfer_ratio']:.2f} |")
    lines += ["", "MAE of each transfer coefficient against the ray-traced transfer (same radius). `T_0` is "
              "`pi Y_0` times the AO, so its error is the AO's scaled; the last column says how much worse "
              "the directional bands are than the AO.", ""]
    lines += ["## Targets", ""] + [f"- {t}" for t in result["targets"]] + [""]
    if result.get("cost"):
        c = result["cost"]
        lines += ["## Cost", "", f"At {c['size']} (table scene, kernel backend, best of {c.get('rounds', 3)} interleaved rounds): GTAO 'high' "
                  f"{c['gtao_ms']:.0f} ms, with `transfer=\"sh2\"` {c['gtao_transfer_ms']:.0f} ms "
                  f"(+{100 * c['transfer_share']:.0f}%); the shading with the SH transfer "
                  f"{c['shading_sh_transfer_ms']:.0f} ms, with the scalar AO {c['shading_ao_ms']:.0f} ms "
                  "(specular occlusion given)."
                  + (f" Bands 0..3 (`transfer=\"sh3\"`): the pass {c['gtao_transfer3_ms']:.0f} ms "
                     f"(+{100 * c['transfer3_share']:.0f}%), the shading {c['shading_sh3_ms']:.0f} ms."
                     if "gtao_transfer3_ms" in c else ""), ""]
    return "\n".join(lines)


def _targets(result: dict) -> list:
    every = result["scenes"]
    # the ratios and comparisons of occlusion modes need something occluded: scenes where under 1% of
    # the pixels have a traced AO below 0.99 (the open plane) are left out of them
    s = {n: x for n, x in every.items() if x["occluded_share"] >= 0.01}
    out = [f"scenes with occlusion (at least 1% of the pixels below 0.99 traced AO), those the ratios below "
           f"cover: {len(s)} of {len(every)}"]
    worse = [(n, li) for n, x in s.items() for li in LIGHTS
             if x["lights"][li]["rows"][f"diffuse={DEFAULT[0]} GTAO"]["radiance"] >= x["lights"][li]["rows"]["unoccluded"]["radiance"]]
    out.append(f"default frame below the unoccluded frame's error on every scene and light: "
               f"{'met' if not worse else 'not met: ' + ', '.join(f'{n}/{li}' for n, li in worse)}")
    if all("diffuse=sh3 GTAO" in x["lights"][li]["rows"] for x in s.values() for li in LIGHTS):
        worse3 = [(n, li) for n, x in s.items() for li in LIGHTS
                  if x["lights"][li]["rows"]["diffuse=sh3 GTAO"]["radiance"] >= x["lights"][li]["rows"]["unoccluded"]["radiance"]]
        out.append(f"the same with the transfer of bands 0..3 (`transfer=\"sh3\"`): "
                   f"{'met' if not worse3 else 'not met: ' + ', '.join(f'{n}/{li}' for n, li in worse3)}")
    # under the white light the traced transfer is exact (the truth's own rays): no floor to compare with
    ratios = [(x["lights"][li]["rows"][f"diffuse={DEFAULT[0]} GTAO"]["diffuse"]
               / max(x["lights"][li]["rows"][f"diffuse={DEFAULT[0]} traced"]["diffuse"], 1e-12), n, li)
              for n, x in s.items() for li in LIGHTS if li != "white"]
    worst = max(ratios)
    out.append(f"default diffuse within 1.5x of the same mode fed by the traced visibility (lights other than white): worst {worst[0]:.2f}x "
               f"({worst[1]}, {worst[2]}); {'met' if worst[0] <= 1.5 else 'not met'} "
               f"(median {statistics.median(r[0] for r in ratios):.2f}x)")
    has3 = all("diffuse=sh3 GTAO" in x["lights"][li]["rows"] for x in s.values() for li in LIGHTS)
    for mode, label in (("sh_transfer", "SH transfer"), ("sh3", "SH transfer of bands 0..3")):
        if mode == "sh3" and not has3:
            continue
        for light, bar in (("sky", 0.7), ("sky_sun", 0.7), ("white", 1.005)):  # white: no worse (within 0.5%)
            for feed in ("GTAO", "traced"):
                gains = [(x["lights"][light]["rows"][f"diffuse={mode} {feed}"]["diffuse"]
                          / max(x["lights"][light]["rows"][f"diffuse=ao {feed}"]["diffuse"], 1e-12), n) for n, x in s.items()]
                worst_gain = max(gains)
                out.append(f"{label} / scalar AO diffuse MAE under '{light}' ({feed}-fed): worst {worst_gain[0]:.2f} "
                           f"({worst_gain[1]}), mean {statistics.mean(g for g, _ in gains):.2f} (target <= {bar:g} on every "
                           f"scene: {'met' if worst_gain[0] <= bar + 1e-9 else 'not met'})")
    beat, unreachable = [], []
    for n, x in s.items():
        for li in LIGHTS:
            rows = x["lights"][li]["rows"]
            best = min(rows[f"specular={m} GTAO"]["radiance_smooth"] for m in SPECULAR if m not in ("none", "lagarde"))
            if not (best < rows["specular=none GTAO"]["radiance_smooth"] and best < rows["specular=lagarde GTAO"]["radiance_smooth"]):
                beat.append(f"{n}/{li}")
                # the ray-traced specular visibility in the same shading: where even it does not beat
                # both, no specular occlusion estimate can in this frame (the split sum's own error)
                traced = rows["specular=traced"]["radiance_smooth"]
                if not (traced < rows["specular=none GTAO"]["radiance_smooth"] and traced < rows["specular=lagarde GTAO"]["radiance_smooth"]):
                    unreachable.append(f"{n}/{li}")
    out.append("best specular mode beats no occlusion and Lagarde on the total frame (roughness <= 0.5): "
               + ("met" if not beat else f"not met on {len(beat)} of {len(s) * len(LIGHTS)}: {', '.join(beat)}"
                  + (f"; on {len(unreachable)} of them ({', '.join(unreachable)}) the ray-traced specular visibility "
                     "does not beat both either" if unreachable else "")))
    worst_t = max(s.items(), key=lambda kv: kv[1]["transfer_ratio"])
    out.append(f"estimator's SH transfer against the traced one, mean coefficient MAE over the AO's (T_0's): worst "
               f"{worst_t[1]['transfer_ratio']:.2f} ({worst_t[0]}), median "
               f"{statistics.median(x['transfer_ratio'] for x in s.values()):.2f}")
    if result.get("cost"):
        c = result["cost"]
        out.append(f"SH transfer adds {100 * c['transfer_share']:.0f}% to the pass (target <= 30%): "
                   f"{'met' if c['transfer_share'] <= 0.3 else 'not met'}; shading {c['shading_sh_transfer_ms']:.0f} ms "
                   f"vs the pass {c['gtao_ms']:.0f} ms (target <=): {'met' if c['shading_sh_transfer_ms'] <= c['gtao_ms'] else 'not met'}")
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="docs/results")
    p.add_argument("--figure", default=None, help="write the figure of lit frames here (PNG)")
    p.add_argument("--size", default="128x96")
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--preset", default="high")
    p.add_argument("--scenes", nargs="*", default=None)
    p.add_argument("--no-flip", action="store_true")
    p.add_argument("--no-cost", action="store_true")
    p.add_argument("--quick", action="store_true", help="two scenes at 48x36, 32 rays, no cost, no figure")
    p.add_argument("--from-json", default=None, help="rewrite the targets and the markdown of a written report")
    p.add_argument("--cost-only", action="store_true", help="with --from-json: measure the cost section again")
    p.add_argument("--figure-only", action="store_true", help="with --figure: draw the figure alone, no report")
    a = p.parse_args(argv)
    if a.figure_only:
        if not a.figure:
            p.error("--figure-only needs --figure PATH")
        _figure(a.figure, ["table", "shelves"], "sky_sun", 256, 192, a.spp, a.preset)
        return
    if a.from_json:
        import json

        result = json.loads(open(a.from_json).read())
        if a.cost_only:
            result["cost"] = _cost()
        result["targets"] = _targets(result)
        write_report(a.out, "shading_report", result, _markdown(result), indent=None)
        return
    w, h = (int(x) for x in a.size.split("x"))
    names = a.scenes or scenes.names()
    spp = a.spp
    if a.quick:
        names, w, h, spp = (a.scenes or ["corner", "table"]), 48, 36, 32
    result = {"machine": machine(), "size": f"{w}x{h}", "spp": spp, "preset": a.preset, "radius": RADIUS, "scenes": {}}
    for name in names:
        t = time.perf_counter()
        result["scenes"][name] = _scene(name, w, h, spp, a.preset, not a.no_flip)
        print(f"{name}: {time.perf_counter() - t:.1f} s", flush=True)
    if not (a.no_cost or a.quick):
        result["cost"] = _cost()
    result["targets"] = _targets(result)
    write_report(a.out, "shading_report", result, _markdown(result), indent=None)
    if a.figure and not a.quick:
        _figure(a.figure, ["table", "shelves"], "sky_sun", 256, 192, 256, a.preset)


if __name__ == "__main__":
    main()
