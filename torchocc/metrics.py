"""Error metrics between an estimate and a reference, over a mask (docs/ground_truth.md).

:func:`error_metrics` gives MAE, RMSE, PSNR and bias; ``perceptual=True`` adds SSIM
(:func:`ssim`, kornia's) and FLIP (:func:`flip`, NVIDIA's LDR-FLIP from the ``flip-evaluator``
package, the ``perceptual`` extra), which rank what a viewer sees: a structured error (wedges,
bands) of a given MAE looks worse than noise of a larger MAE, and FLIP says so where MAE cannot.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from ._checks import InputError

__all__ = ["error_metrics", "ssim", "flip", "hdr_flip"]


def error_metrics(estimate: torch.Tensor, reference: torch.Tensor, mask: Optional[torch.Tensor] = None,
                  perceptual: bool = False) -> dict:
    """MAE, RMSE, PSNR (peak 1) and mean signed bias (estimate − reference) over ``mask``.

    ``mask`` broadcasts against the images; pixels where it is false are ignored. A positive
    bias means the estimate is too bright (too little occlusion). ``perceptual=True`` adds
    ``"ssim"`` and ``"flip"`` (single-channel ``(B,1,H,W)`` images in [0,1]).
    """
    diff = estimate.double() - reference.double()
    if mask is not None:
        diff = diff[mask.expand_as(diff)]
    diff = diff.flatten()
    if diff.numel() == 0:
        out = {"mae": math.nan, "rmse": math.nan, "psnr": math.nan, "bias": math.nan, "pixels": 0}
        return {**out, "ssim": math.nan, "flip": math.nan} if perceptual else out
    mse = float(diff.pow(2).mean())
    out = {
        "mae": float(diff.abs().mean()),
        "rmse": math.sqrt(mse),
        "psnr": (10.0 * math.log10(1.0 / mse)) if mse > 0 else math.inf,
        "bias": float(diff.mean()),
        "pixels": int(diff.numel()),
    }
    if perceptual:
        out["ssim"] = ssim(estimate, reference, mask)
        out["flip"] = flip(estimate, reference, mask)
    return out


def _grey_pair(estimate: torch.Tensor, reference: torch.Tensor, name: str):
    if estimate.dim() != 4 or estimate.shape[1] != 1 or estimate.shape != reference.shape:
        raise InputError(f"{name}: expected two (B,1,H,W) images of one shape, got {tuple(estimate.shape)} and "
                         f"{tuple(reference.shape)}")
    return estimate.detach().double().clamp(0, 1), reference.detach().double().clamp(0, 1)


def _masked_mean(values: torch.Tensor, mask: Optional[torch.Tensor]) -> float:
    if mask is None:
        return float(values.mean())
    picked = values[mask.expand_as(values)]
    return float(picked.mean()) if picked.numel() else math.nan


def ssim(estimate: torch.Tensor, reference: torch.Tensor, mask: Optional[torch.Tensor] = None, window: int = 11) -> float:
    """Mean structural similarity (Wang et al. 2004; kornia's, Gaussian window of ``window`` pixels,
    sigma 1.5, peak 1) of two ``(B,1,H,W)`` images in [0,1], over ``mask``: 1 for identical images."""
    from kornia.metrics import ssim as kornia_ssim

    est, ref = _grey_pair(estimate, reference, "ssim")
    return _masked_mean(kornia_ssim(est, ref, window, max_val=1.0), mask)


def flip(estimate: torch.Tensor, reference: torch.Tensor, mask: Optional[torch.Tensor] = None, ppd: float = 67.0) -> float:
    """Mean LDR-FLIP error (Andersson et al. 2020, NVIDIA's ``flip-evaluator``) of two ``(B,1,H,W)``
    images in [0,1] shown as grey images (display values), over ``mask``: 0 for identical images.
    ``ppd``: pixels per degree of visual angle (FLIP's default 67: a 0.7 m wide 4K monitor at 0.7 m)."""
    try:
        import flip_evaluator
    except ImportError as exc:
        raise ImportError("torchocc.metrics.flip needs flip-evaluator: install the 'perceptual' extra "
                          "(pip install 'torchocc[perceptual]')") from exc
    est, ref = _grey_pair(estimate, reference, "flip")
    maps = []
    for e, r in zip(est[:, 0], ref[:, 0]):
        rgb = [x.float().numpy()[..., None].repeat(3, axis=2) for x in (r, e)]
        error_map, _, _ = flip_evaluator.evaluate(rgb[0], rgb[1], "LDR", applyMagma=False, parameters={"ppd": float(ppd)})
        maps.append(torch.from_numpy(error_map[..., 0].copy()).double())
    return _masked_mean(torch.stack(maps)[:, None], None if mask is None else mask.cpu())


def hdr_flip(estimate: torch.Tensor, reference: torch.Tensor, mask: Optional[torch.Tensor] = None, ppd: float = 67.0) -> float:
    """Mean HDR-FLIP error (Andersson et al. 2021, NVIDIA's ``flip-evaluator``) of two linear HDR
    colour images ``(B,3,H,W)`` (linear sRGB primaries), over ``mask (B,1,H,W)``: 0 for identical
    images. FLIP tone-maps both over a range of exposures that it derives from the reference
    (ACES), so every estimate of one reference is judged at the same exposures."""
    try:
        import flip_evaluator
    except ImportError as exc:
        raise ImportError("torchocc.metrics.hdr_flip needs flip-evaluator: install the 'perceptual' extra "
                          "(pip install 'torchocc[perceptual]')") from exc
    if estimate.shape != reference.shape or estimate.dim() != 4 or estimate.shape[1] != 3:
        raise InputError(f"hdr_flip: expected two (B,3,H,W) images of one shape, got {tuple(estimate.shape)} "
                         f"and {tuple(reference.shape)}")
    maps = []
    for e, r in zip(estimate, reference):
        rgb = [x.detach().float().clamp_min(0.0).permute(1, 2, 0).cpu().numpy().copy() for x in (r, e)]
        error_map, _, _ = flip_evaluator.evaluate(rgb[0], rgb[1], "HDR", applyMagma=False, parameters={"ppd": float(ppd)})
        error_map = error_map if error_map.ndim == 2 else error_map[..., 0]
        maps.append(torch.from_numpy(error_map.copy()).double())
    return _masked_mean(torch.stack(maps)[:, None], None if mask is None else mask.cpu())
