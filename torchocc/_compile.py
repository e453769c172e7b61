"""``gtao(compile=True)``: the estimator's chunks through ``torch.compile``, built once per process,
and the dynamo settings they need. Kept apart from the public API in :mod:`torchocc.gtao`."""

from __future__ import annotations

import warnings

import torch

from ._scan import ScanOptions, chunk_frame, run_chunk, scan_chunk

__all__ = ["chunk_runner"]

_COMPILED: dict = {"frame": None, "scan": None, "failed": False}
_RECOMPILE_LIMIT = 64  # compiled option sets per process (each GTAO configuration is one)


def chunk_runner(opts: ScanOptions, compiled: bool):
    """``run_chunk``, or its compiled form: ``chunk_frame`` and ``scan_chunk`` through
    ``torch.compile`` (built once per process; dynamic shapes, so a new resolution or the last,
    shorter chunk of rows does not recompile). Two graphs rather than one: the slice geometry is
    then a materialised input of the scan, whose samples inductor runs as one flat loop over the
    pixels (1080p "high": 0.61 s against 0.74 s as one graph, bench_speed.py on 2 cores)."""
    if not compiled or _COMPILED["failed"]:
        return run_chunk
    if _COMPILED["scan"] is None:
        # Every gather index is clamped into its texture before the read, so inductor's per-read
        # bounds assertion is redundant (it costs ~10% of the scan on CPU).
        options = {"assert_indirect_indexing": False}
        _COMPILED["frame"] = torch.compile(chunk_frame, dynamic=True, fullgraph=True, options=options)
        _COMPILED["scan"] = torch.compile(scan_chunk, dynamic=True, fullgraph=True, options=options)

    def run(texture, back, z, normal, valid, k, dir_noise, step_noise, r0, height, block_rows, opts, directions):
        if not _COMPILED["failed"]:
            # Fresh contiguous tensors: the compiled code guards on memory layout and on the bases
            # of views, which would recompile it for another caller's layout or chunking.
            z, normal, valid, k, dir_noise, step_noise = (
                x.clone(memory_format=torch.contiguous_format) for x in (z, normal, valid, k, dir_noise, step_noise))
            try:
                # the options' floats are constants of the compiled code (they choose its branches);
                # every option set is a graph of its own, so dynamo's default limit of 8 graphs per
                # function would be reached by a sweep over presets (and then fail under fullgraph)
                limit = max(int(torch._dynamo.config.recompile_limit), _RECOMPILE_LIMIT)
                with torch._dynamo.config.patch(specialize_float=True, recompile_limit=limit):
                    frame = _COMPILED["frame"](z, normal, k, dir_noise, r0, height, opts)
                    return _COMPILED["scan"](texture, back, frame, k, normal, valid, step_noise, r0, block_rows, opts,
                                             directions)
            except Exception as exc:  # no C++ compiler, unsupported device, ...: stay correct, warn once
                _COMPILED["failed"] = True
                warnings.warn(f"torchocc.gtao(compile=True): torch.compile failed ({type(exc).__name__}: {exc}); "
                              "running in eager mode", RuntimeWarning, stacklevel=3)
        return run_chunk(texture, back, z, normal, valid, k, dir_noise, step_noise, r0, height, block_rows, opts, directions)

    return run


