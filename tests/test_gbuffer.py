import math

import pytest
import torch

from torchocc import GBuffer, InputError, validation


def make(b=2, h=6, w=8, **over):
    fields = dict(
        depth=torch.full((b, 1, h, w), 2.0),
        normal=torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(b, 3, h, w).clone(),
        intrinsics=torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]]),
        albedo=torch.full((b, 3, h, w), 0.5),
        roughness=torch.full((b, 1, h, w), 0.3),
        world_from_view=torch.eye(4).expand(b, 4, 4).clone(),
    )
    fields.update(over)
    return GBuffer(**fields)


def test_valid_construction_broadcasts_intrinsics():
    g = make()
    assert g.intrinsics.shape == (2, 3, 3)
    assert (g.batch_size, g.height, g.width) == (2, 6, 8)
    assert g.has_albedo and g.has_roughness and g.has_pose


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("depth", torch.ones(2, 6, 8), r"GBuffer.depth: expected shape \(B, 1, H, W\) with 4 dims, got \(2, 6, 8\)"),
        ("depth", torch.ones(2, 2, 6, 8), r"GBuffer.depth: .*dim 1 must be 1, is 2"),
        ("normal", torch.ones(2, 4, 6, 8), r"GBuffer.normal: .*dim 1 must be 3, is 4"),
        ("normal", torch.ones(2, 3, 6, 9), r"GBuffer.normal: size W=9 does not match depth \(W=8\)"),
        ("albedo", torch.ones(2, 3, 5, 8), r"GBuffer.albedo: size H=5 does not match depth \(H=6\)"),
        ("roughness", torch.ones(3, 1, 6, 8), r"GBuffer.roughness: size B=3 does not match depth \(B=2\)"),
        ("intrinsics", torch.eye(4), r"GBuffer.intrinsics: .*dim 0 must be 3, is 4"),
        ("intrinsics", torch.eye(3).expand(3, 3, 3), r"GBuffer.intrinsics: batch size 3 does not match"),
        ("world_from_view", torch.eye(4).expand(3, 4, 4), r"GBuffer.world_from_view: batch size 3"),
        ("depth", torch.ones(2, 1, 6, 8, dtype=torch.int32), r"GBuffer.depth: expected a floating-point tensor, got dtype torch.int32"),
        ("normal", [1, 2, 3], r"GBuffer.normal: expected a torch.Tensor, got list"),
    ],
)
def test_bad_shapes_and_types(field, value, match):
    with pytest.raises(InputError, match=match):
        make(**{field: value})


def test_nan_and_negative_depth_are_counted():
    d = torch.full((2, 1, 6, 8), 2.0)
    d[0, 0, 0, :3] = float("nan")
    d[1, 0, 2, 2] = -1.0
    with pytest.raises(ValueError, match=r"GBuffer.depth: 3 NaN \(first at element 0, row 0, column 0\) and 1 negative \(first at "
                                           r"element 1, row 2, column 2\) value\(s\) out of 96"):
        make(depth=d)
    with validation(False):
        make(depth=d)  # validation can be turned off


def test_zero_and_inf_depth_are_background_not_errors():
    d = torch.full((2, 1, 6, 8), 2.0)
    d[0, 0, 0, 0] = 0.0
    d[1, 0, 0, 0] = math.inf
    make(depth=d)


def test_device_mismatch():
    with pytest.raises(InputError, match=r"GBuffer.normal: on device meta, but depth is on cpu"):
        make(normal=torch.empty(2, 3, 6, 8, device="meta"))


def test_to_stack_and_index():
    g = make()
    g64 = g.to(torch.float64)
    assert g64.depth.dtype == torch.float64 and g64.world_from_view.dtype == torch.float64
    both = GBuffer.stack([g, g[0]])
    assert both.batch_size == 3 and both.intrinsics.shape == (3, 3, 3)
    assert torch.equal(both[2].depth, g[0].depth)
    with pytest.raises(InputError, match="field 'albedo' is missing in buffer"):
        GBuffer.stack([g, g.replace(albedo=None)])


def test_frozen():
    g = make()
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        g.depth = torch.ones(1)
