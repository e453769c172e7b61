"""G-buffers in other renderers' conventions, read into a :class:`~torchocc.GBuffer` and checked.

Every layout is a small adapter that finds a frame's passes and says what they hold (a
:class:`_Raw`); one converter turns that into view z, OpenCV-frame view normals and ``K``
(docs/conventions.md), and the consistency checks measure whether the result is what the files
meant. The layouts, their file names and defaults are in docs/gbuffers.md:

==========  ===============================================================================
layout      files
==========  ===============================================================================
torchocc    one EXR: ``Z``, ``N.x/y/z``, header ``torchocc.intrinsics`` (:mod:`torchocc.io`)
vray        one EXR per pass: ``<name>_Position.exr`` / ``<name>_VRaySamplerInfo.exr``
            (camera-space points, OpenGL frame), ``<name>_normal.exr`` (``n*0.5+0.5``, OpenGL
            frame), header ``cameraFov`` (horizontal, degrees)
blender     a multilayer EXR (``<ViewLayer>.Depth.Z``, ``<ViewLayer>.Normal.X/Y/Z`` in world
            space, optional ``DiffCol``) + a camera JSON (scripts/blender_export_camera.py)
opengl      one EXR: ``Z`` (distance along -z) or an NDC depth buffer, normals in the OpenGL
            camera frame, ``K`` from ``fov`` / ``intrinsics``
nerf        ``transforms.json`` (``fl_x``/``fl_y``/``cx``/``cy`` or ``camera_angle_x``; per-frame
            ``transform_matrix``, OpenGL camera-to-world) + depth images (EXR or 16-bit PNG)
==========  ===============================================================================

A check that fails raises :class:`LayoutError` with the file, the measured figure and, where
another convention would pass, the setting that fixes it.
"""

from .checks import CHECK_LIMITS, check_gbuffer
from .conventions import Layout, LayoutError, convert, fov_of, k_from_fov
from .discovery import frame_files, frame_sources, frame_stem
from .inspect import describe, guess_layout
from .readers import read_frame, read_gbuffer, read_raw, read_source

__all__ = ["Layout", "LayoutError", "read_gbuffer", "read_frame", "read_raw", "read_source", "check_gbuffer",
           "guess_layout", "describe", "frame_files", "frame_sources", "frame_stem", "convert", "k_from_fov", "fov_of", "CHECK_LIMITS"]
