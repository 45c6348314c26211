"""The result of one render, shared by the C++-backed renderer and the PyTorch reference."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """What a render returns (see docs/renderer.md, "Outputs").

    All tensors are on the inputs' device and in the inputs' floating dtype, except ``radii``.

    Attributes:
        image: [H, W, 3] composited colour, ``C + T * background`` (same units as the input colours).
        alpha: [H, W] accumulated opacity ``1 - T`` in [0, 1], T the final transmittance.
        radii: [N] int32 screen radius in pixels, ``ceil(max(ex, ey))`` of the opacity-aware
            footprint; 0 for a culled Gaussian (behind the near plane, degenerate, too transparent,
            or with no pixel centre inside its footprint box).
        means2d: [N, 2] projected 2D means in pixels (x right, y down; pixel (u, v) has its centre at
            (u + 0.5, v + 0.5)). It is the tensor the compositing used, so after ``backward`` its
            ``.grad`` is the 2D-mean gradient that densification uses.
        depths: [N] camera-frame z of each Gaussian centre (world units), the key of the depth sort.
    """

    image: torch.Tensor
    alpha: torch.Tensor
    radii: torch.Tensor
    means2d: torch.Tensor
    depths: torch.Tensor
