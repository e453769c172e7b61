"""torchocc: accurate indirect occlusion (GTAO, GTSO) as batched PyTorch modules.

Implements Jimenez, Wu, Pesce, Jarabo, *Practical Realtime Strategies for Accurate Indirect
Occlusion* (ATVI-TR-16-01, 2016) over G-buffers in the conventions of docs/conventions.md, measured against
Monte Carlo ground truth. ``import torchocc`` loads nothing heavy: each name imports its module
(torch, kornia, numpy) on first use, and the OpenEXR, pyrender and Embree parts their dependency.
"""

import importlib
import sys
import types

# Every name is imported on first use (PEP 562), so that ``import torchocc.cli`` for ``torchocc
# --help`` loads neither torch nor kornia; ``import torchocc`` then costs nothing until a name is used.
_LAZY = {
    "InputError": "._errors", "set_validation": "._checks", "validation": "._checks", "GBuffer": ".gbuffer",
    "GTAO": ".gtao", "GTAOResult": ".gtao", "gtao": ".gtao", "GTSO": ".gtso", "env_brdf": ".gtso", "gtso": ".gtso",
    "MultiBounce": ".multibounce", "multibounce": ".multibounce", "OcclusionPipeline": ".pipeline",
    "PipelineConfig": ".pipeline", "TemporalAccumulator": ".temporal", "read_gbuffer": ".layouts",
    "DeferredShading": ".shading", "EnvironmentLight": ".shading",
}
_SUBMODULES = ("camera", "io", "scenes", "reference", "layouts", "metrics", "evaluation", "options", "config", "batch", "shading", "sh")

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
    "read_gbuffer",
    "DeferredShading",
    "EnvironmentLight",
    "io",
    "scenes",
    "reference",
]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'torchocc' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBMODULES))


class _Package(types.ModuleType):
    """Importing the submodule ``torchocc.gtao`` makes the import system set the package's ``gtao``
    to that module; the function of the same name must stay what ``torchocc.gtao`` means."""

    def __setattr__(self, name, value):
        if name in _LAZY and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
