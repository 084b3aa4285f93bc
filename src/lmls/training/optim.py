"""The optimiser every lmls trainer uses: Adam with its fused kernel.

torch's default Adam on a CPU loops over the parameters and makes about ten
passes over each tensor per step; the fused kernel makes one. On BC's
2F x 512 first layer (F = 8192, the 4 x 4 pooled trunk) one step takes about a
fifth of the time (`benchmarks/bench_optimizer.py`), and the optimiser had
been more than half of BC's training time. The update is Adam's, equal to
the per-tensor loop's to rounding. A run resumed from a checkpoint saved by
the per-tensor loop keeps it (`load_state_dict` restores the saved setting),
so its updates stay those of its first epochs.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["adam"]


def adam(parameters: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam (betas 0.9, 0.999, no weight decay) over `parameters`, fused on CPU and CUDA."""
    return torch.optim.Adam(list(parameters), lr=lr, fused=True)
