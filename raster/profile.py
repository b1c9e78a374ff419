"""Per-stage timing for `raster bench`: stage boundaries evaluate their outputs and note Dr.Jit's
kernel execution time since the last boundary."""
from __future__ import annotations

import drjit as dr

# Per-stage timing for `raster bench`: when a list, each stage boundary evaluates the stage's
# outputs and appends (stage, seconds of kernel execution) from Dr.Jit's kernel history. Off
# (None) in normal renders, where stages fuse freely.
PROFILE: list | None = None


def mark(stage: str, *arrays) -> None:
    if PROFILE is None:
        return
    dr.eval(*arrays)
    dr.sync_thread()
    PROFILE.append((stage, sum(h.get("execution_time", 0.0) for h in dr.kernel_history()) / 1000.0))
