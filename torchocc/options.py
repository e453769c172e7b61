"""Every option of the estimator and the pipeline, declared once: name, type, range, default, doc.

:func:`torchocc.gtao`, :class:`torchocc.GTAO`, :class:`torchocc.PipelineConfig` and the YAML
loader of ``torchocc run`` take their defaults from these tables and validate through
:meth:`Option.check`, so a range is written in one place and an error names the key the same
way everywhere. ``python scripts/make_options_md.py`` writes them as markdown to docs/options.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

from ._errors import InputError

__all__ = ["Option", "GTAO_OPTIONS", "PIPELINE_OPTIONS", "RUN_OPTIONS", "INPUT_OPTIONS", "check_gtao_options", "check_shading_options", "defaults",
           "LAYOUTS", "DEPTH_KINDS", "NORMAL_FRAMES", "NORMAL_ENCODINGS", "VIEW_FRAMES", "FOV_AXES",
           "DEPTH_SAMPLING", "OFF_SCREEN", "BACKENDS", "DOWNSAMPLE_MODES", "METHODS", "APERTURES", "NOISE", "WEIGHTING", "FALLOFF_SHAPES", "OCCLUSION", "THICKNESS_MODELS", "TRANSFER", "OUTPUTS", "LIGHTS", "SHADING_DIFFUSE", "SHADING_SPECULAR", "SHADING_OPTIONS", "MAX_SECTORS",
           "THICKNESS_PER_RADIUS", "SILHOUETTE_SLOPE", "CHUNK_SAMPLES", "SCENE_FRAMES", "SCENE_SIZE", "PRESETS", "PRESET_OPTION"]

DEPTH_SAMPLING = ("nearest", "bilinear", "bilinear_inv", "plane")
NOISE = ("none", "paper", "r2")
WEIGHTING = ("cosine", "uniform")
FALLOFF_SHAPES = ("linear", "smooth")
OFF_SCREEN = ("extend", "empty")  # what a sample beyond the image's border reads (torchocc._scan.onto_image)
OCCLUSION = ("horizon", "bitmask")
THICKNESS_MODELS = ("extent", "faces", "constant")
TRANSFER = ("none", "sh2", "sh3")
TRANSFER_ORDER = {"sh2": 2, "sh3": 3}  # the highest SH band of each transfer
BACKENDS = ("auto", "kernel", "torch")
DOWNSAMPLE_MODES = ("nearest", "mean_inv", "min", "max")
METHODS = ("cone_lobe", "cone_lobe_3d", "bitmask", "cone_cone", "cone_cone_exact", "lagarde", "ao")  # GTSO's methods (torchocc.gtso)
APERTURES = ("filament", "uludag")  # the reflection cone's aperture models (torchocc.gtso)
OUTPUTS = ("visibility", "bent_normal", "multibounce", "specular_occlusion", "transfer", "radiance")
LIGHTS = ("white", "sky", "sky_sun", "studio")  # the procedural environment lights (torchocc.shading)
SHADING_DIFFUSE = ("none", "ao", "multibounce", "bent_normal", "sh_transfer")  # torchocc.shading's diffuse modes
SHADING_SPECULAR = ("none", "gtso")
# G-buffer layouts and conventions (torchocc.layouts, docs/gbuffers.md)
LAYOUTS = ("torchocc", "vray", "blender", "opengl", "nerf")
DEPTH_KINDS = ("z", "ray_distance", "position", "ndc")
NORMAL_FRAMES = ("view_opencv", "view_opengl", "world")
NORMAL_ENCODINGS = ("signed", "unit")
VIEW_FRAMES = ("view_opencv", "view_opengl")
FOV_AXES = ("x", "y")
MAX_SECTORS = 62  # bits of one int64 per side, below its sign bit
# The bitmask model's default object thickness cap, as a fraction of the radius (scale-free: a
# scene and its radius scaled together keep their occlusion): each slab is as thick as its
# object's visible width, at most this (thickness_model="extent"), or exactly this with
# thickness_model="constant". Tuned against the mesh ground truth on the procedural scenes, the
# meshes held out (`python scripts/gtao_vs_raytraced.py --thickness`, docs/results/gtao_thickness.md,
# 256x192, "high" = 2x16): 0.3 of 0.1 ... 1.0, with mean MAE 0.0165 (procedural) / 0.0113 (meshes)
# at radius 1 and 0.0123 / 0.0087 at 0.5. The best constant, 0.2, gets 0.0182 / 0.0116 and 0.0150 /
# 0.0082.
THICKNESS_PER_RADIUS = 0.3
# thickness_model="faces": near its silhouette an object's thickness grows from 0 at most this many
# times as fast as the world distance to the outline (torchocc.thickness.face_thickness; tuned on the
# procedural scenes with the meshes held out, scripts/thickness_prior_study.py)
SILHOUETTE_SLOPE = 8.0
# Samples per block of the horizon search (bench_speed.py measured 2^18..2^22 on 2 cores).
CHUNK_SAMPLES = 1 << 20
# `torchocc run`'s built-in scene inputs (scene:NAME): frames of the camera path, and their size
SCENE_FRAMES = 8
SCENE_SIZE = (320, 240)


@dataclass(frozen=True)
class Option:
    """One option: ``kind`` is ``"int"``, ``"float"``, ``"bool"``, ``"str"``, ``"matrix"`` (3x3),
    ``"choice"`` (one of ``choices``) or ``"subset"`` (a list of ``choices``); numbers lie in ``[low, high]``, each end
    open where ``low_open`` / ``high_open``; ``extra`` holds further accepted values (``"all"``
    steps, ``None`` thickness).

    Example:
        >>> GTAO_OPTIONS["steps"].expected()
        "an integer in [1, 4096] or 'all'"
        >>> GTAO_OPTIONS["falloff"].check(1.5)
        Traceback (most recent call last):
        ...
        torchocc.InputError: falloff = 1.5: expected a number in [0, 1]
    """

    name: str
    kind: str
    default: Any
    doc: str
    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple = ()
    extra: tuple = ()

    def expected(self) -> str:
        """What the option accepts, in words (used by every error message)."""
        if self.kind == "bool":
            text = "true or false"
        elif self.kind == "str":
            text = "a non-empty string"
        elif self.kind == "matrix":
            text = "a 3x3 matrix (three rows of three numbers)"
        elif self.kind == "choice":
            text = "one of " + ", ".join(repr(c) for c in self.choices)
        elif self.kind == "subset":
            text = "a list of " + ", ".join(repr(c) for c in self.choices)
        else:
            noun = "an integer" if self.kind == "int" else "a number"
            low = "-inf" if self.low is None else _fmt(self.low)
            high = "inf" if self.high is None else _fmt(self.high)
            text = f"{noun} in {'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"
        for value in self.extra:
            text += f" or {value!r}"
        return text

    def ok(self, value) -> bool:
        if any(value is e or (isinstance(e, str) and value == e) for e in self.extra):
            return True
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "str":
            return isinstance(value, str) and bool(value)
        if self.kind == "matrix":
            return (isinstance(value, (list, tuple)) and len(value) == 3
                    and all(isinstance(r, (list, tuple)) and len(r) == 3 for r in value)
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                            for r in value for x in r))
        if self.kind == "choice":
            return isinstance(value, str) and value in self.choices
        if self.kind == "subset":
            return isinstance(value, (list, tuple)) and all(isinstance(v, str) and v in self.choices for v in value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind == "int" and not isinstance(value, int):
            return False
        if math.isnan(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            return False
        return True

    def check(self, value, key: Optional[str] = None, where: str = "") -> None:
        """Raise :class:`~torchocc.InputError` ``"{where}{key} = {value!r}: expected ..."`` unless valid."""
        if not self.ok(value):
            raise InputError(f"{where}{key or self.name} = {value!r}: expected {self.expected()}")


def _fmt(x: float) -> str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def _table(*options: Option) -> dict:
    return {o.name: o for o in options}


INF = math.inf

# The estimator (torchocc.gtao / torchocc.GTAO; the ``gtao:`` block of a config, where ``per_call``
# options are set by the pipeline instead).
GTAO_OPTIONS: dict[str, Option] = _table(
    Option("radius", "float", 1.0, low=0.0, high=INF, doc=(
        "the ambient-occlusion radius (world units): occluders farther than this from the point do not "
        "count. The horizon search reaches ``radius * radius_scale`` (default 1.2x, a tuned compensation, see "
        "``radius_scale``) and fades samples out over the last ``falloff`` of that reach; ``math.inf`` "
        "searches each slice to the image border with no falloff.")),
    Option("slices", "int", 4, low=1, high=1024, doc="slices per pixel, spaced uniformly in azimuth around ``V``."),
    Option("steps", "int", 8, low=1, high=4096, extra=("all",), doc=(
        "samples per side of each slice, or ``\"all\"`` for every pixel along the slice.")),
    Option("falloff", "float", 0.2, low=0.0, high=1.0, doc=(
        "fraction of the search reach over which a sample's weight fades to 0 (0 = hard cut); faded samples "
        "blend toward the tangent-plane horizon (XeGTAO's choice).")),
    Option("thickness", "float", 0.0, low=0.0, high=1.0, high_open=True, doc=(
        "horizon model only, the paper's thickness heuristic (§4.3): 0 = pure heightfield; otherwise a "
        "horizon relaxes toward the samples below it, by this fraction of the gap per search radius of "
        "samples (per screen distance, so the result does not depend on the step count).")),
    Option("weighting", "choice", "cosine", choices=WEIGHTING, doc=(
        "``\"cosine\"`` (the paper) or ``\"uniform\"`` (HBAO-style baseline).")),
    Option("noise", "choice", "none", choices=NOISE, doc=(
        "``\"none\"``, ``\"paper\"`` (4x4 tile + temporal rotations/offsets by ``frame``) or ``\"r2\"`` "
        "(the same 16 strata filled by the R2 sequence over frames).")),
    Option("spatial_filter", "bool", False, doc=(
        "average each pixel's 4x4 window after estimation, edge-aware (depth tolerance 0.02 z, normal weight "
        "``max(n.n', 0)^8``; the window alternates with ``frame``): with ``noise`` on, a window holds 16 slice "
        "rotations, so the fixed-direction wedges of ``noise=\"none\"`` become 16x more directions "
        "(the presets' choice, docs/gtao.md). In a pipeline the filter runs as its ``spatial`` stage, with "
        "``spatial_depth_sigma`` and ``spatial_normal_power``.")),
    Option("max_radius_px", "float", 256.0, low=0.0, low_open=True, high=INF, doc=(
        "clamp of the projected radius in pixels (ignored for ``radius=inf``).")),
    Option("bent_normals", "bool", False, doc=(
        "also return the bent normal (the paper's Algorithm 2; from the free sectors for the bitmask). "
        "Set by the pipeline from its outputs.")),
    Option("return_slices", "bool", False, doc=(
        "also return each slice's visibility (``GTAOResult.slices``: horizons and, for the bitmask, its "
        "sectors), what ``gtso(method=\"bitmask\")`` integrates the reflection lobe over; unfiltered "
        "(the 4x4 filter acts on the averages only). Set by the pipeline from its GTSO method.")),
    Option("transfer", "choice", "none", choices=TRANSFER, doc=(
        "``\"sh2\"``: also return the SH transfer vector (``GTAOResult.transfer``, ``(B,9,H,W)`` in view space): "
        "the projection of ``V(w) max(0, n.w)`` onto the real spherical harmonics of bands 0..2, integrated "
        "exactly over each slice's visible directions (docs/shading.md). Its dot product with a light's SH "
        "is the occluded irradiance under that light, which a scalar AO gets wrong wherever the light is "
        "directional. ``\"sh3\"``: bands 0..3, ``(B,16,H,W)``, closer under a sun or a studio light. "
        "Filtered with the visibility where ``spatial_filter`` is on.")),
    Option("incidence_slice", "bool", True, doc=(
        "with ``return_slices``: also scan one slice per pixel in the plane of the view vector and the normal, "
        "which holds the mirror direction, for ``gtso(method=\"bitmask\")`` only (not in the AO average; one "
        "more slice of cost).")),
    Option("incidence_steps", "int", None, low=1, high=4096, extra=(None,), doc=(
        "samples per side of the incidence slice; ``None``: as many as ``steps`` (``steps=\"all\"``: all). "
        "``scripts/gtso_report.py`` measures 1x, 2x and 4x: twice the steps lowers GTSO's mean error by "
        "about 1% at twice this slice's cost (docs/gtso.md).")),
    Option("depth_sampling", "choice", "bilinear_inv", choices=DEPTH_SAMPLING, doc=(
        "``\"nearest\"``, ``\"bilinear\"`` (in z), ``\"bilinear_inv\"`` (in 1/z: exact for planes) or "
        "``\"plane\"``: the nearest texel's 1/z continued along its surface's screen gradient to the sample "
        "(exact for planes, and never a blend of two surfaces across a depth edge, so a board a few pixels "
        "thin is found by as many steps as land on it; builds the surface texture for either model; the "
        "``high`` and ``ultra`` presets' reads; docs/gtao.md, \"Depth reads\").")),
    Option("off_screen", "choice", "extend", choices=OFF_SCREEN, doc=(
        "what a sample beyond the image's border reads. ``\"extend\"``: the surface at the nearest border "
        "point, continued as a plane (``1/z`` is affine on screen on a plane) by its one-sided difference to "
        "the texel inside: a floor or wall the frame cuts off keeps occluding what stands on it, "
        "which removed about a sixth of the mean error against the mesh (docs/results/README.md). "
        "``\"empty\"``: nothing (the previous behaviour; a point near the border loses the occluders beyond it). "
        "With ``radius=inf`` the search ends at the border either way.")),
    Option("step_power", "float", 1.0, low=1.0, high=16.0, doc=(
        "sample distribution exponent: step k sits at ``((k+offset)/steps)**power`` of the reach "
        "(XeGTAO's SampleDistributionPower); unused for ``steps=\"all\"``.")),
    Option("radius_scale", "float", 1.2, low=0.0, low_open=True, high=100.0, doc=(
        "the horizon search reaches ``radius * radius_scale`` (XeGTAO's RadiusMultiplier): a heuristic that "
        "compensates the heightfield's missing geometry, tuned against the mesh ground truth (docs/results/README.md).")),
    Option("falloff_shape", "choice", "linear", choices=FALLOFF_SHAPES, doc=(
        "``\"linear\"`` ramp of the falloff weight (XeGTAO) or ``\"smooth\"`` (its smoothstep).")),
    Option("occlusion", "choice", "bitmask", choices=OCCLUSION, doc=(
        "``\"bitmask\"`` (the default; visibility bitmask, Therrien et al. 2023: each sample is a slab from its "
        "front to its back that occludes only the directions between them, so light passes behind and under "
        "thin objects; docs/bitmask.md) or ``\"horizon\"`` (the paper's model: everything behind the depth "
        "buffer is solid; faster, and haloed around thin and floating geometry).")),
    Option("object_thickness", "float", None, low=0.0, low_open=True, high=INF, extra=(None,), doc=(
        "bitmask only: view-z distance from a sample's front to its back where no second layer is given, and "
        "the largest depth step between two samples of one surface (world units; ``math.inf`` reproduces "
        f"the horizon model). ``None``: ``{THICKNESS_PER_RADIUS} * radius`` (tuned against the mesh ground "
        "truth; infinite for an infinite radius). With ``thickness_model=\"extent\"`` (the default) or "
        "``\"faces\"`` the cap of each pixel's estimated thickness.")),
    Option("thickness_model", "choice", "extent", choices=THICKNESS_MODELS, doc=(
        "bitmask only, where no second layer is given: ``\"extent\"`` (the default, and the ``low`` and ``medium`` "
        "presets') gives each pixel the thickness "
        "of its object's visible width (the smaller world extent of its surface along the image row and column, "
        "plus a pixel, at most ``object_thickness``), so that slats, posts and rails let light through behind "
        "them; ``\"faces\"`` (the ``high`` and ``ultra`` presets') bounds that also by the faces around the pixel: a "
        "plate as thick as its rim is tall, and thin near its object's silhouette (``silhouette_slope``; that bound "
        "needs 32 steps or more to pay, so ``high`` leaves it off); ``\"constant\"``: ``object_thickness`` "
        "everywhere (docs/bitmask.md).")),
    Option("silhouette_slope", "float", SILHOUETTE_SLOPE, low=0.0, low_open=True, high=INF, doc=(
        "bitmask only, with ``thickness_model=\"faces\"``: near its object's silhouette a pixel's thickness grows "
        "from zero at most this many times as fast as the world distance to the outline (a convex object is thin "
        "there); ``math.inf``: no silhouette bound, only the extent and the rims (the ``high`` preset's: at 16 "
        "steps the thin slabs it gives are the ones the steps miss; docs/bitmask.md).")),
    Option("sectors", "int", 32, low=1, high=MAX_SECTORS, doc=(
        "bitmask only: sectors per side of a slice, each carrying the same cosine-weighted measure "
        "(at most the bits of one int64 below its sign bit).")),
    Option("clamp", "bool", True, doc=(
        "clamp the visibility to [0,1]. The estimate never exceeds 1, but a few noisy slices of a heavily "
        "occluded pixel can fall below 0; denoisers that average noisy estimates (``clamp=False``) clamp "
        "after averaging to stay unbiased. Set by the pipeline.")),
    Option("backend", "choice", "auto", choices=BACKENDS, doc=(
        "what runs the scan and the 4x4 filter: ``\"kernel\"`` the per-pixel kernels (Dr.Jit, the ``kernel`` "
        "extra; CPU and CUDA from one source, docs/kernel.md), ``\"torch\"`` the tensor-op reference path, "
        "``\"auto\"`` the kernel "
        "where Dr.Jit imports and supports the device, else the torch path with one warning saying why. Inputs "
        "that require grad, ``compile=True`` and calls inside ``torch.compile`` always run the torch path.")),
    Option("compile", "bool", False, doc=(
        "run the torch path's chunks through ``torch.compile`` (compiled once per process and option set, for "
        "any resolution): the texture reads and the arithmetic of a pass fuse into one loop. Selects the torch "
        "path; falls back to eager mode, with a warning, where compiling fails.")),
    Option("chunk_samples", "int", CHUNK_SAMPLES, low=0, high=1 << 40, doc=(
        "depth samples evaluated at once in eager mode (rows of pixels x slices x 2 sides x steps; 0 = "
        "everything at once; compiled chunks hold this many pixel-slice sides): bounds the peak memory at any "
        "resolution and step count; results do not depend on it.")),
)
# Named presets: slices x steps per side, each slice rotated per pixel (R2 noise in the paper's
# 4x4 strata) and the 4x4 tile averaged by the edge-aware filter, so that no preset shows the
# wedges of a few fixed slice directions. The split of each budget of samples between slices and
# steps is measured on every built-in scene against the mesh ground truth (`python
# scripts/preset_study.py`, docs/results/preset_study.md, 320x240, R = 1): with 16 rotations per
# slice in a filtered tile, steps buy more than slices, since a thin occluder between two steps is
# missed by every slice alike. Mean MAE without / with the second layer at 8 samples 0.0154 /
# 0.0178 (1x8) against 0.0251 / 0.0281 (2x4); at 16 0.0117 / 0.0108 (1x16) against 0.0142 / 0.0168
# (2x8); at 32 0.0105 / 0.0097 (2x16) against 0.0117 / 0.0089 (1x32) and 0.0140 / 0.0166 (4x8, the
# old "high"; "high" takes the split that wins without the layer); at 128 0.0104 / 0.0075 (4x32)
# against 0.0102 / 0.0094 (8x16).
# "paper" is the paper's production setting (1 slice, 6 steps per side, its spatio-temporal
# noise; meant for half resolution + temporal accumulation, XeGTAO README). "reference" keeps
# 32 fixed directions and no filter: an exhaustive quadrature for studies, not for pictures.
# The rotated presets place their steps at ((k + offset) / steps)^1.5 of the reach, denser near the
# pixel: at "high" the lowest mean MAE of the default model among powers 1, 1.25, 1.5 and 2 (0.0133
# against 0.0139 at even spacing; 256x192, R = 1, every built-in scene), and the horizon model
# within 2% of even spacing (`python scripts/step_study.py`, docs/results/step_study.md). The raw
# defaults keep even spacing, which the 4 fixed slices x 8 steps measured best with.
STEP_POWER = 1.5
PRESETS: dict[str, dict] = {
    "low": dict(slices=1, steps=8, noise="r2", spatial_filter=True, step_power=STEP_POWER),
    "medium": dict(slices=1, steps=16, noise="r2", spatial_filter=True, step_power=STEP_POWER),
    # the faces' thickness without its silhouette bound: at 16 steps the thin slabs near outlines are
    # the ones the steps miss most (docs/bitmask.md, "Thickness from the faces around it")
    "high": dict(slices=2, steps=16, noise="r2", spatial_filter=True, step_power=STEP_POWER, thickness_model="faces",
                 silhouette_slope=INF, depth_sampling="plane"),
    # 32 steps find enough of the thin things that the faces' thickness pays (docs/bitmask.md)
    "ultra": dict(slices=4, steps=32, noise="r2", spatial_filter=True, step_power=STEP_POWER, thickness_model="faces",
                  depth_sampling="plane"),
    "paper": dict(slices=1, steps=6, noise="paper", spatial_filter=True, occlusion="horizon"),
    "reference": dict(slices=32, steps=64),
}
PRESET_OPTION = Option("preset", "choice", None, choices=tuple(PRESETS), doc="named slices x steps, applied first.")

# set by OcclusionPipeline per call, not by a config
PER_CALL = ("bent_normals", "return_slices", "clamp", "transfer")

# The pipeline's stages (PipelineConfig and the top level of a config; ``gtao`` is the dict above).
PIPELINE_OPTIONS: dict[str, Option] = _table(
    Option("resolution", "int", 1, low=1, high=16, doc="integer downsample factor for GTAO (1 = full, 2 = the paper's half)."),
    Option("downsample", "choice", "nearest", choices=DOWNSAMPLE_MODES, doc="depth downsample mode."),
    Option("spatial", "bool", False, doc=(
        "run the 4x4 edge-aware filter over the noise tile (its window alternates every frame); it also runs "
        "where the estimator options set ``spatial_filter`` (the presets do).")),
    Option("spatial_depth_sigma", "float", 0.02, low=0.0, low_open=True, high=10.0, doc=(
        "the spatial filter's relative depth tolerance: weight ``exp(-(dz / (sigma z))^2)``.")),
    Option("spatial_normal_power", "float", 8.0, low=0.0, high=1000.0, doc=(
        "the spatial filter's normal weight ``max(n.n', 0)^power``.")),
    Option("temporal", "bool", False, doc="accumulate over frames with reprojection (needs poses)."),
    Option("temporal_max_frames", "int", 24, low=1, high=100000, doc="frames of history at most (the exponential average's 1/alpha)."),
    Option("temporal_depth_tolerance", "float", 0.02, low=0.0, low_open=True, high=10.0, doc=(
        "relative depth difference beyond which a texel of the reprojected history does not count (each of the "
        "four texels around the reprojected point is tested; none counting is a disocclusion: docs/gtao.md).")),
    Option("temporal_normal_tolerance_deg", "float", 30.0, low=0.0, high=180.0, doc=(
        "where the frames have normals, the angle between a reprojected history texel's normal and the point's above "
        "which the texel does not count (the faces of a crease are two surfaces; 180: depth alone; docs/gtao.md).")),
    Option("temporal_cut_rotation_deg", "float", 30.0, low=0.0, high=180.0, doc=(
        "a camera rotation between two frames above this (degrees) is a cut: the history restarts.")),
    Option("temporal_cut_translation", "float", INF, low=0.0, low_open=True, high=INF, doc=(
        "a camera translation between two frames above this (scene units) is a cut: the history restarts.")),
    Option("upsample_depth_sigma", "float", 0.05, low=0.0, low_open=True, high=10.0, doc=(
        "relative depth tolerance of the depth-aware upsample.")),
    Option("multibounce", "bool", True, doc="apply the multi-bounce fit when the G-buffer has albedo."),
    Option("gtso_method", "choice", "cone_lobe", choices=METHODS, doc="the specular occlusion stage's method."),
    Option("gtso_cone_aperture", "choice", "filament", choices=APERTURES, doc="the reflection cone's aperture model."),
    Option("gtso_normalize", "bool", True, doc=(
        "divide the cone methods' specular occlusion by the open hemisphere's (the paper's final form; false: by "
        "the whole lobe).")),
    Option("gtso_lobe_samples", "int", 32, low=1, high=4096, doc=(
        "GGX lobe samples per pixel of ``gtso_method: bitmask`` (one Sobol set for every pixel).")),
    Option("outputs", "subset", ("visibility", "multibounce"), choices=OUTPUTS, doc=(
        "what to return / write (``specular_occlusion`` needs roughness, ``multibounce`` albedo; ``transfer`` the "
        "nine SH transfer coefficients in view space, sixteen with ``shading.transfer: sh3``; ``radiance`` the lit "
        "frame, which needs a ``shading`` block "
        "and is added by it).")),
    Option("temporal_required", "bool", False, doc="raise instead of skipping temporal when a G-buffer has no pose."),
)

# The lit frame (PipelineConfig.shading, the ``shading:`` block of a config; torchocc.shading).
SHADING_OPTIONS: dict[str, Option] = _table(
    Option("light", "str", "sky", doc=(
        f"the environment: a procedural light ({', '.join(LIGHTS)}) or the path of a lat-long EXR (R, G, B; "
        "docs/shading.md; in a config, relative to the config's folder).")),
    Option("diffuse", "choice", "sh_transfer", choices=SHADING_DIFFUSE, doc=(
        "how the occlusion darkens the diffuse light: ``none``, ``ao`` (times the visibility), ``multibounce`` "
        "(times the multi-bounce fit), ``bent_normal`` (the irradiance along the bent normal times the visibility) "
        "or ``sh_transfer`` (the SH transfer vector: directional, docs/shading.md).")),
    Option("transfer", "choice", "sh2", choices=TRANSFER[1:], doc=(
        "the SH transfer that ``diffuse: sh_transfer`` reads and the ``transfer`` output writes: ``sh2`` (bands "
        "0..2, nine coefficients) or ``sh3`` (bands 0..3, sixteen: closer under a sun or a studio light, at a "
        "larger share of the pass; docs/shading.md).")),
    Option("specular", "choice", "gtso", choices=SHADING_SPECULAR, doc=(
        "``gtso``: the specular light times the pipeline's specular occlusion (``gtso_method``); ``none``: unoccluded.")),
    Option("exposure", "float", 1.0, low=0.0, low_open=True, high=1e6, doc=(
        "scale of the radiance in the tone-mapped PNG (the EXR keeps the linear radiance).")),
    Option("metalness", "float", 0.0, low=0.0, high=1.0, doc="the metalness of every surface (0: dielectrics, F0 = 0.04)."),
    Option("roughness", "float", 0.5, low=0.0, high=1.0, doc="the perceptual roughness where the G-buffer has none."),
    Option("png", "bool", True, doc="``torchocc run``: also write the tone-mapped sRGB frame as ``<frame>_lit.png``."),
)

# ``torchocc run`` only (written files).
RUN_OPTIONS: dict[str, Option] = _table(
    Option("previews", "bool", False, doc="PNG previews next to the EXRs."),
    Option("half_outputs", "bool", True, doc="write output layers as half floats."),
    Option("sheets", "bool", False, doc=(
        "a labelled PNG sheet per frame next to its EXR (normals, albedo and the outputs; no ground truth: "
        "the mesh is not known for files). Needs matplotlib (the ``plot`` extra).")),
)


# How input G-buffers are read (the ``input:`` block of a config; torchocc.layouts.Layout). ``None``
# leaves a convention to the layout (docs/gbuffers.md lists each layout's).
INPUT_OPTIONS: dict[str, Option] = _table(
    Option("layout", "choice", "torchocc", choices=LAYOUTS, doc=(
        "the files' convention: ``torchocc`` (this library's EXR), ``vray`` (one EXR per pass), ``blender`` "
        "(multilayer EXR + camera JSON), ``opengl`` (one EXR, OpenGL camera frame), ``nerf`` (transforms.json + "
        "depth images).")),
    Option("depth_kind", "choice", None, choices=DEPTH_KINDS, extra=(None,), doc=(
        "what the depth holds: view ``z``, ``ray_distance`` (to the camera centre), a ``position`` pass (view-space "
        "points) or an ``ndc`` depth buffer in [0,1] (needs ``near`` and ``far``).")),
    Option("normal_frame", "choice", None, choices=NORMAL_FRAMES, extra=(None,), doc=(
        "the normals' frame: ``view_opencv`` (x right, y down, z forward), ``view_opengl`` (y up, looking down -z) "
        "or ``world`` (needs the camera pose).")),
    Option("normal_encoding", "choice", None, choices=NORMAL_ENCODINGS, extra=(None,), doc=(
        "``signed`` components in [-1,1] or ``unit``: stored as ``n*0.5+0.5``.")),
    Option("position_frame", "choice", None, choices=VIEW_FRAMES, extra=(None,), doc=(
        "the frame of a position pass (``depth_kind: position``).")),
    Option("intrinsics", "matrix", None, extra=(None,), doc=(
        "the 3x3 camera matrix in pixels (pixel centres at integer coordinates, docs/conventions.md); overrides "
        "the files'.")),
    Option("fov", "float", None, low=0.0, high=180.0, low_open=True, high_open=True, extra=(None,), doc=(
        "field of view in degrees along ``fov_axis`` (square pixels, centred principal point); overrides the files'.")),
    Option("fov_axis", "choice", "x", choices=FOV_AXES, doc="the image axis ``fov`` spans (``x``: horizontal)."),
    Option("near", "float", None, low=0.0, low_open=True, high=INF, extra=(None,), doc="near plane (``ndc`` depth)."),
    Option("far", "float", None, low=0.0, low_open=True, high=INF, extra=(None,), doc="far plane (``ndc`` depth)."),
    Option("depth_scale", "float", None, low=0.0, low_open=True, high=INF, extra=(None,), doc=(
        "world units per stored unit of an integer (PNG) depth image (nerf; default: the transforms.json "
        "``depth_unit_scale_factor``).")),
    Option("max_depth", "float", 1e9, low=0.0, low_open=True, high=INF, doc=(
        "depths at or beyond this are background (renderers write 1e10 or the half-float maximum there).")),
    Option("camera", "str", None, extra=(None,), doc=(
        "blender: the camera JSON (default: ``<file stem>.json`` or ``camera.json`` beside the EXR); nerf: the "
        "transforms.json (default: found beside the depth image or one or two folders up).")),
    Option("view_layer", "str", None, extra=(None,), doc="blender: the view layer whose passes to read (default: the only one)."),
    Option("checks", "bool", True, doc=(
        "run the consistency checks on load (normals facing the camera, unit normals, depth against normals, "
        "a position pass against the intrinsics) and refuse a G-buffer that fails one.")),
)


def defaults(table: dict) -> dict:
    """``{name: default}`` of an option table."""
    return {name: o.default for name, o in table.items()}


def check_shading_options(options: dict, where: str = "", prefix: str = "shading.", as_key: bool = False) -> dict:
    """Validate a ``shading`` block (unknown keys and values, naming ``{where}{prefix}{key}``, as
    ``key '...'`` with ``as_key``, a config's form) and return it with every key at its value or
    default."""
    if not isinstance(options, dict):
        raise InputError(f"{where}{prefix.rstrip('.')} = {options!r}: expected a mapping of shading options")
    for key, value in options.items():
        if key not in SHADING_OPTIONS:
            import difflib

            hint = difflib.get_close_matches(key, list(SHADING_OPTIONS), n=1)
            raise InputError(f"{where}unknown key '{prefix}{key}'" + (f" (did you mean '{prefix}{hint[0]}'?)" if hint else "")
                             + f"; the shading keys are {', '.join(SHADING_OPTIONS)}")
        SHADING_OPTIONS[key].check(value, f"key '{prefix}{key}'" if as_key else prefix + key, where)
    return {name: options.get(name, o.default) for name, o in SHADING_OPTIONS.items()}


def check_gtao_options(options: dict, where: str = "", prefix: str = "") -> None:
    """Validate estimator options (every value, then the rules between them); raise
    :class:`~torchocc.InputError` naming the first bad key as ``{where}{prefix}{key}``."""
    for key, value in options.items():
        if key not in GTAO_OPTIONS:
            raise InputError(f"{where}unknown option '{prefix}{key}'; expected one of {', '.join(GTAO_OPTIONS)}")
        GTAO_OPTIONS[key].check(value, prefix + key, where)
    if options.get("occlusion", GTAO_OPTIONS["occlusion"].default) == "bitmask" and \
            options.get("thickness", GTAO_OPTIONS["thickness"].default) > 0:
        raise InputError(f"{where}{prefix}thickness = {options['thickness']!r}: the horizon model's heuristic, which "
                         f"needs {prefix}occlusion = 'horizon'; the bitmask model (the default) takes "
                         f"{prefix}object_thickness instead")


def option_docs(table: dict, indent: str = "        ") -> str:
    """The table as the ``Args:`` lines of a docstring."""
    import textwrap

    lines = []
    for o in table.values():
        body = f"{o.name}: {o.doc} Default ``{o.default!r}``; {o.expected()}."
        lines += textwrap.wrap(body, 100, initial_indent=indent, subsequent_indent=indent + "    ",
                               break_on_hyphens=False)
    return "\n".join(lines)


def markdown() -> str:
    """docs/options.md: every table as markdown."""
    out = ["# Options", "",
           "Generated by `python scripts/make_options_md.py` from `torchocc/options.py`, the one",
           "declaration that `torchocc.gtao`, `torchocc.GTAO`, `PipelineConfig` and `torchocc run`'s YAML",
           "loader all use (a test checks that this file is current).", ""]
    sections = (("Estimator: `gtao(...)`, `GTAO(...)`, the `gtao:` block of a config", GTAO_OPTIONS,
                 f"`{'`, `'.join(PER_CALL)}` are set by the pipeline from its outputs, not by a config. "
                 "A config's `gtao:` block also takes `preset:` (the named slices x steps of `torchocc.gtao.PRESETS`), "
                 "applied before the other keys."),
                ("Pipeline: `PipelineConfig(...)`, the top level of a config", PIPELINE_OPTIONS, ""),
                ("The lit frame: `PipelineConfig(shading={...})`, the `shading:` block of a config", SHADING_OPTIONS,
                 "Present (even empty: `shading: {}`), it adds the `radiance` output: the G-buffer's lit frame under the "
                 "light (torchocc.shading.DeferredShading, docs/shading.md); the G-buffer needs albedo and a camera pose."),
                ("`torchocc run` only", RUN_OPTIONS, ""),
                ("Input G-buffers: `read_gbuffer(path, layout=...)`, the `input:` block of a config", INPUT_OPTIONS,
                 "`None` leaves a convention to the layout; docs/gbuffers.md gives each layout's."))
    for title, table, note in sections:
        out += [f"## {title}", ""]
        if note:
            out += [note, ""]
        out += ["| option | default | accepts | meaning |", "|---|---|---|---|"]
        for o in table.values():
            doc = o.doc.replace("|", "\\|")
            out.append(f"| `{o.name}` | `{o.default!r}` | {o.expected()} | {doc} |")
        out.append("")
    return "\n".join(out)

