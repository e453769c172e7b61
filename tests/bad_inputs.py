"""Broken G-buffers, each as a change to a good frame's (depth, normal, K) and a phrase that every
refusal of it contains: shared by tests/test_validation.py and scripts/bad_input_table.py."""

import torch


def _zero_focal(d, n, k):
    k = k.clone()
    k[..., 0, 0] = 0.0
    return d, n, k


def _zero_normals(d, n, k):
    return d, torch.zeros_like(n), k


def _nan_depth(d, n, k):
    d = d.clone()
    d[..., 5, 7] = float("nan")
    return d, n, k


def _negative_depth(d, n, k):
    d = d.clone()
    d[..., 10:12, 10:12] = -1.0
    return d, n, k


def _inf_hole(d, n, k):
    d = d.clone()
    d[..., 12, 16] = float("inf")  # inside the box's face: every neighbour a surface
    return d, n, k


def _gl_normals(d, n, k):
    return d, n * torch.tensor([1.0, -1.0, -1.0]).view(1, 3, 1, 1), k


def _unit_encoded(d, n, k):
    return d, n * 0.5 + 0.5, k


def _nan_normals(d, n, k):
    n = n.clone()
    n[:, :, 12, 16] = float("nan")
    return d, n, k


def _far_principal_point(d, n, k):
    k = k.clone()
    k[..., 0, 2] = 5000.0
    return d, n, k


CASES = {
    "zero focal length": (_zero_focal, "focal lengths must be positive"),
    "all-zero normals": (_zero_normals, "normal: zero at 100.0% of the surface pixels"),
    "NaN depth": (_nan_depth, "depth: 1 NaN (first at row 5, column 7)"),
    "negative depth": (_negative_depth, "4 negative"),
    "+inf inside a surface": (_inf_hole, "1 +inf pixel(s) inside surfaces (first at row 12, column 16)"),
    "OpenGL-frame normals": (_gl_normals, "of the normals face the camera"),
    "unit-encoded normals": (_unit_encoded, "not unit length"),
    "NaN normals": (_nan_normals, "normal: 1 non-finite value(s) at surface pixels"),
    "principal point far outside": (_far_principal_point, "principal point (5000, "),
}


