"""Ground-truth references, independent of the estimators they judge.

``reference`` never imports the fast path (``torchocc.gtao``) and the fast path never imports
``reference``; both share only the camera conventions of :mod:`torchocc.camera`.
"""

from .heightfield import heightfield_ao

__all__ = ["heightfield_ao"]
