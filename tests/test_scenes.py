
import numpy as np
import pytest
import torch
from conftest import needs_embree, needs_render

from torchocc import camera

pytestmark = needs_render


def _plane_truth(g):
    """Analytic view-space z and normal of the world plane y = 0 for a rendered G-buffer."""
    k = g.intrinsics.double()
    pose = g.world_from_view[0].double()
    rays = camera.pixel_rays(k, g.height, g.width)[0]
    rot, origin = pose[:3, :3], pose[:3, 3]
    world_dirs = torch.einsum("ij,jhw->ihw", rot, rays)
    z = -origin[1] / world_dirs[1]
    normal = rot.T @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    return z, normal


@pytest.mark.parametrize("frame", [0, 7])
def test_plane_depth_normals_and_intrinsics(frame):
    from torchocc import scenes

    g, _ = scenes.render("plane", 96, 72, frame=frame)
    z, n_true = _plane_truth(g)
    depth = g.depth[0, 0].double()
    assert bool((depth > 0).all())
    assert float(((depth - z).abs() / z).max()) < 1e-5
    n = g.normal[0].double()
    n = n / n.norm(dim=0, keepdim=True)
    cross = torch.linalg.cross(n, n_true.view(3, 1, 1).expand_as(n), dim=0).norm(dim=0)
    dot = torch.einsum("i,ihw->hw", n_true, n)
    angle_deg = torch.rad2deg(torch.atan2(cross, dot))
    assert float(angle_deg.max()) < 0.01
    # intrinsics convention: unprojected pixels land on the plane y = 0 (a cx/cy off by 0.5 px fails)
    pts = camera.unproject(g.depth.double(), g.intrinsics.double())[0]
    world = torch.einsum("ij,jhw->ihw", g.world_from_view[0, :3, :3].double(), pts) + g.world_from_view[0, :3, 3].double().view(3, 1, 1)
    assert float((world[1].abs() / depth).max()) < 1e-5


@pytest.mark.parametrize("name", ["plane", "corner", "spheres", "pillars", "stairs", "box"])
def test_every_procedural_scene_renders(name, scene_cache):
    g, geo = scene_cache(name, 48, 36)
    assert g.depth.shape == (1, 1, 36, 48) and g.has_albedo and g.has_roughness and g.has_pose
    valid = g.depth > 0
    assert valid.float().mean() > 0.3
    n = g.normal
    assert torch.allclose(n.norm(dim=1, keepdim=True)[valid], torch.ones(1))
    view = camera.view_vectors(g.intrinsics, 36, 48)
    assert float((n * view).sum(1, keepdim=True)[valid].min()) >= 0  # facing the camera
    assert float(g.albedo.min()) >= 0 and float(g.albedo.max()) <= 1
    assert len(geo.faces) == len(geo.face_albedo) == len(geo.face_roughness)
    # the rendered albedo values are exactly the geometry's per-object albedos
    palette = {tuple(np.round(a, 5)) for a in geo.face_albedo}
    seen = {tuple(np.round(a, 5)) for a in g.albedo[0].permute(1, 2, 0)[valid[0, 0]].numpy()}
    assert seen <= palette


@needs_embree
@pytest.mark.parametrize("name", ["plane", "corner", "spheres", "pillars", "stairs", "box", "table", "slats", "shelves"])
def test_scene_depth_matches_ray_traced_geometry(name):
    """pyrender's depth of every pixel centre against Embree's primary hit of the same triangles
    through the same camera (an independent rasteriser and ray tracer): both see a surface at the
    same pixels, and over every such pixel (at least 60% of the image, so the test cannot pass on
    little) the relative depth difference is a median <= 7e-7 and a 99th percentile <= 2e-6
    (measured at most 4.6e-7 and 1.3e-6, float32 interpolation; 1.5x): a uniform scale error of 1e-5 fails."""
    from torchocc import scenes
    from torchocc.reference import primary_hits

    g, geo = scenes.render(name, 96, 72, dtype=torch.float64)
    hits = primary_hits(geo, g)
    depth, traced, hit = g.depth[0, 0].numpy(), hits["depth"][0], hits["hit"][0]
    assert ((depth > 0) == hit).mean() >= 0.999
    both = hit & (depth > 0)
    assert both.mean() >= 0.6, both.mean()
    rel = np.abs(depth - traced)[both] / traced[both]
    assert np.median(rel) <= 7e-7 and np.quantile(rel, 0.99) <= 2e-6, (np.median(rel), np.quantile(rel, 0.99))


def test_camera_path_moves_smoothly():
    from torchocc import scenes

    path = scenes.camera_path("spheres")
    p0, p1 = path.pose(0), path.pose(1)
    assert 0 < np.linalg.norm(p1[:3, 3] - p0[:3, 3]) < 0.2
    assert np.allclose(p0[:3, :3].T @ p0[:3, :3], np.eye(3))


def test_mesh_scenes_listed_when_present():
    from torchocc import scenes

    folder = scenes.mesh_dir()
    if folder is None:
        pytest.skip("no test meshes folder (set TORCHOCC_MESH_DIR)")
    names = scenes.names()
    assert "mesh:suzanne" in names
    g, geo = scenes.render("mesh:suzanne", 48, 36)
    mesh_vertices = geo.vertices[np.unique(geo.faces[geo.face_object == 1])]
    extent = mesh_vertices.max(0) - mesh_vertices.min(0)
    assert mesh_vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # resting on the ground plane
    assert extent.max() == pytest.approx(1.0, rel=1e-9)  # normalised to a unit bounding box
    assert (g.depth > 0).float().mean() > 0.3


def test_unknown_scene():
    from torchocc import scenes

    with pytest.raises(KeyError, match="unknown scene 'nope'"):
        scenes.render("nope", 8, 8)
