"""Image operations run in blocks of rows, so that their full-size temporaries become block-sized
(docs/kernel.md, "Memory")."""

from __future__ import annotations

from typing import Callable, Optional

import torch

__all__ = ["in_row_blocks"]


def in_row_blocks(compute: Callable[[int, int], torch.Tensor], height: int, rows: int, before: int = 0, after: int = 0,
                  out: Optional[torch.Tensor] = None, like: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``compute(a, e)``, the result for image rows ``a:e`` of a ``(B,C,H,W)`` operation whose output row
    depends on the input rows ``before`` above and ``after`` below it, evaluated in blocks of ``rows``
    output rows, each with those rows of context (clipped at the image's edges), and written into
    ``out`` (a new tensor shaped like ``like`` if ``None``). Every output row is computed exactly as
    in one block, provided that ``compute`` treats the rows beyond its slab as beyond the image only
    at the image's own edges, which the context rows ensure."""
    rows = max(1, rows)
    if rows >= height and out is None:
        return compute(0, height)
    if out is None:
        out = torch.empty_like(like)
    for r0 in range(0, height, rows):
        r1 = min(height, r0 + rows)
        a, e = max(0, r0 - before), min(height, r1 + after)
        out[:, :, r0:r1] = compute(a, e)[:, :, r0 - a:r1 - a]
    return out
