"""Ground-truth references, independent of the estimators they judge.

``reference`` never imports the fast path (``torchocc.gtao``) and the fast path never imports
``reference``; both share only the camera conventions of :mod:`torchocc.camera`.

* :func:`heightfield_ao`: Monte Carlo through the same depth buffer (isolates estimator bugs).
* :func:`raytraced_ao`: Embree ray tracing of the real scene, single and multi-bounce.
* :func:`raytraced_specular_occlusion`: Embree, GGX visible-normal samples (specular occlusion).
* :func:`raytraced_shading`, :func:`raytraced_transfer`: Embree, lit frames under an environment
  light and the SH transfer vector.
"""

from .heightfield import heightfield_ao
from .raytrace import EmbreeTracer, comparison_mask, primary_hits, raytraced_ao, raytraced_specular_occlusion
from .shading import raytraced_shading, raytraced_transfer

__all__ = ["heightfield_ao", "raytraced_ao", "primary_hits", "comparison_mask", "EmbreeTracer", "raytraced_specular_occlusion",
           "raytraced_shading", "raytraced_transfer"]
