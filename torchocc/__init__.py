"""torchocc: accurate indirect occlusion (GTAO, GTSO) as batched PyTorch modules.

Implements Jimenez, Wu, Pesce, Jarabo, *Practical Realtime Strategies for Accurate Indirect
Occlusion* (ATVI-TR-16-01, 2016) over G-buffers in the conventions of docs/conventions.md, measured against
Monte Carlo ground truth. ``import torchocc`` loads only torch, kornia and numpy; the OpenEXR,
pyrender and Embree parts import their dependency when first used.
"""

from . import camera
from ._checks import InputError, set_validation, validation
from .gbuffer import GBuffer
from .gtao import GTAO, GTAOResult, gtao
from .gtso import GTSO, env_brdf, gtso
from .multibounce import MultiBounce, multibounce
from .pipeline import OcclusionPipeline, PipelineConfig
from .temporal import TemporalAccumulator

__version__ = "0.1.0"

__all__ = [
    "camera",
    "GBuffer",
    "InputError",
    "set_validation",
    "validation",
    "gtao",
    "GTAO",
    "GTAOResult",
    "gtso",
    "GTSO",
    "env_brdf",
    "multibounce",
    "MultiBounce",
    "PipelineConfig",
    "OcclusionPipeline",
    "TemporalAccumulator",
    "io",
    "scenes",
    "reference",
]


def __getattr__(name):
    # Lazy submodules: their heavy optional dependencies load on first use only.
    import importlib

    if name in ("io", "scenes", "reference"):
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'torchocc' has no attribute {name!r}")
