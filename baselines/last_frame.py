"""Last-frame baseline: the last observed grid, repeated (the paper's sanity floor)."""
from __future__ import annotations

import torch

from ogmbench.grid import GridSpec


class LastFrame(torch.nn.Module):
    """Repeats the last past OGM for every future frame. Deterministic, no parameters.

    :param grid: Grid of the store (unused: the model works on any grid size).
    """

    name = "last-frame"
    stochastic = False
    inputs = ("ogm",)

    def __init__(self, grid: GridSpec | None = None):
        super().__init__()
        self.grid = grid

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <torch.float32: B, P, H, W>.
        :return: <torch.float32: B, 1, horizon, H, W>, every frame ``ogm[:, -1]``: a broadcast
            view (stride 0 over the frames), which the evaluator scores as one grid per window
            instead of ``horizon`` copies; ``.contiguous()`` it before writing into it."""
        last = batch["ogm"][:, -1].to(torch.float32)
        return last[:, None, None].expand(-1, 1, horizon, -1, -1)
