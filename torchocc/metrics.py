"""Error metrics between an estimate and a reference, over a mask (docs/ground_truth.md)."""

from __future__ import annotations

import math
from typing import Optional

import torch

__all__ = ["error_metrics"]


def error_metrics(estimate: torch.Tensor, reference: torch.Tensor, mask: Optional[torch.Tensor] = None) -> dict:
    """MAE, RMSE, PSNR (peak 1) and mean signed bias (estimate − reference) over ``mask``.

    ``mask`` broadcasts against the images; pixels where it is false are ignored. A positive
    bias means the estimate is too bright (too little occlusion).
    """
    diff = estimate.double() - reference.double()
    if mask is not None:
        diff = diff[mask.expand_as(diff)]
    diff = diff.flatten()
    if diff.numel() == 0:
        return {"mae": math.nan, "rmse": math.nan, "psnr": math.nan, "bias": math.nan, "pixels": 0}
    mse = float(diff.pow(2).mean())
    return {
        "mae": float(diff.abs().mean()),
        "rmse": math.sqrt(mse),
        "psnr": (10.0 * math.log10(1.0 / mse)) if mse > 0 else math.inf,
        "bias": float(diff.mean()),
        "pixels": int(diff.numel()),
    }
