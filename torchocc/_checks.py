"""Input validation shared by every public entry point.

Checks run once at the boundary and raise :class:`InputError` (a ``ValueError``) whose message
names the tensor, what was expected and what came. Value checks (NaN / negative depth) need a
host sync, so they are skipped under ``torch.compile`` and can be switched off globally with
:func:`set_validation` or the environment variable ``TORCHOCC_VALIDATE=0``.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator, Sequence

import torch

__all__ = ["InputError", "set_validation", "validation_enabled", "validation"]

_VALIDATE = os.environ.get("TORCHOCC_VALIDATE", "1") not in ("0", "false", "False", "")


class InputError(ValueError):
    """Bad input to a torchocc function: the message names the argument and the problem."""


def set_validation(enabled: bool) -> None:
    """Turn the value checks (NaN / negative depth, non-finite intrinsics) on or off globally."""
    global _VALIDATE
    _VALIDATE = bool(enabled)


def validation_enabled() -> bool:
    if _is_compiling():
        return False
    return _VALIDATE


@contextmanager
def validation(enabled: bool) -> Iterator[None]:
    """Context manager form of :func:`set_validation`."""
    global _VALIDATE
    old = _VALIDATE
    _VALIDATE = bool(enabled)
    try:
        yield
    finally:
        _VALIDATE = old


def _is_compiling() -> bool:
    try:
        return bool(torch.compiler.is_compiling())
    except AttributeError:  # pragma: no cover - old torch
        return False


def check_tensor(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise InputError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise InputError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: torch.Tensor, template: Sequence[str], name: str) -> dict[str, int]:
    """Check ``x.shape`` against a template such as ``["B", "3", "H", "W"]``.

    Letters are free sizes (returned in the dict), digits are fixed sizes.
    """
    if x.dim() != len(template):
        raise InputError(
            f"{name}: expected shape ({', '.join(template)}) with {len(template)} dims, "
            f"got {tuple(x.shape)} with {x.dim()} dims"
        )
    sizes: dict[str, int] = {}
    for axis, (want, got) in enumerate(zip(template, x.shape)):
        if want.isdigit():
            if int(want) != got:
                raise InputError(
                    f"{name}: expected shape ({', '.join(template)}), got {tuple(x.shape)} "
                    f"(dim {axis} must be {want}, is {got})"
                )
        else:
            sizes[want] = int(got)
    return sizes


def check_same(sizes: dict[str, int], other: dict[str, int], name: str, other_name: str) -> None:
    for key, value in other.items():
        if key in sizes and sizes[key] != value:
            raise InputError(
                f"{name}: size {key}={value} does not match {other_name} ({key}={sizes[key]})"
            )


def check_device(x: torch.Tensor, device: torch.device, name: str, ref_name: str) -> None:
    if x.device != device:
        raise InputError(f"{name}: on device {x.device}, but {ref_name} is on {device}")


def check_depth_values(depth: torch.Tensor, name: str = "depth") -> None:
    """docs/conventions.md: NaN or negative depth is invalid input (0 and +inf mean background)."""
    if not validation_enabled():
        return
    bad_nan = int(torch.isnan(depth).sum())
    bad_neg = int((depth < 0).sum())
    if bad_nan or bad_neg:
        parts = []
        if bad_nan:
            parts.append(f"{bad_nan} NaN")
        if bad_neg:
            parts.append(f"{bad_neg} negative")
        raise InputError(
            f"{name}: {' and '.join(parts)} value(s) out of {depth.numel()}; depth must be view-space z > 0, "
            "with 0 or +inf for background (turn checks off with torchocc.set_validation(False))"
        )


def check_finite(x: torch.Tensor, name: str) -> None:
    if not validation_enabled():
        return
    bad = int((~torch.isfinite(x)).sum())
    if bad:
        raise InputError(f"{name}: {bad} non-finite value(s) out of {x.numel()}")


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """docs/conventions.md: half types are computed in float32 inside, float32/float64 as they are."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype
