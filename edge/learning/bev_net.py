"""The project's BEV instance-segmentation network (PyTorch, training only).

A compact U-Net: `widths` channels per level (each level halves the image), two 3 x 3
convolutions with batch norm and ReLU per block, transposed-convolution upsampling with
skip connections, and a 1 x 1 head with one plane per output (`EDGE_OUTPUTS`:
foreground and centre as logits, offsets raw; `BOUNDARY_OUTPUTS` adds the
instance-boundary logit). Fully convolutional: any image whose sides are a
multiple of 2**(levels - 1) runs; the BEV segmenter pads to that.
"""

from __future__ import annotations

import torch
from torch import nn

from edge.perception.instance_decode import EDGE_OUTPUTS

HEAT_WEIGHT = 200.0
OFFSET_WEIGHT = 10.0
#: the boundary plane's BCE, its rare positives (a few % of the pixels) weighted up
BOUNDARY_WEIGHT = 2.0
BOUNDARY_POSITIVE_WEIGHT = 4.0
#: L1 of the sigmoid interior-distance plane on the foreground
DISTANCE_WEIGHT = 10.0


def _block(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(inputs, outputs, 3, padding=1, bias=False), nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True),
        nn.Conv2d(outputs, outputs, 3, padding=1, bias=False), nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True))


class BevUNet(nn.Module):
    def __init__(self, in_channels: int, widths: tuple[int, ...] = (16, 32, 48, 64),
                 outputs: int = len(EDGE_OUTPUTS)) -> None:
        super().__init__()
        self.widths = widths
        self.down = nn.ModuleList()
        previous = in_channels
        for width in widths:
            self.down.append(_block(previous, width))
            previous = width
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for width in reversed(widths[:-1]):
            self.up.append(nn.ConvTranspose2d(previous, width, 2, stride=2))
            self.merge.append(_block(2 * width, width))
            previous = width
        self.head = nn.Conv2d(previous, outputs, 1)
        # centre logits start low: the heatmap is nearly all zero
        with torch.no_grad():
            self.head.bias[1] = -4.0

    @property
    def multiple(self) -> int:
        return 2 ** (len(self.widths) - 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        skips = []
        x = image
        for level, block in enumerate(self.down):
            x = block(x)
            if level < len(self.down) - 1:
                skips.append(x)
                x = self.pool(x)
        for up, merge in zip(self.up, self.merge, strict=True):
            x = up(x)
            x = merge(torch.cat([x, skips.pop()], dim=1))
        return self.head(x)


def bev_loss(output: torch.Tensor, target: torch.Tensor, *, fg_weight: float = 1.0,
             offset_weight: float = OFFSET_WEIGHT, weighted: bool = False) -> torch.Tensor:
    """`fg_weight` x foreground BCE + `HEAT_WEIGHT` x MSE of the sigmoid heatmap against
    the Gaussians (Panoptic-DeepLab's weighting, which brings peaks up within a few
    hundred steps where a focal loss took thousands) + `offset_weight` x L1 on
    foreground offsets (`weighted`: weighed by the target's last plane,
    `bev_data.offset_weights`; else each foreground pixel alike); with a boundary plane
    in both, + `BOUNDARY_WEIGHT` x its BCE with the positives weighted
    `BOUNDARY_POSITIVE_WEIGHT`; with the interior-distance plane in both, +
    `DISTANCE_WEIGHT` x the L1 of its sigmoid on the foreground."""
    fg_logit, centre_logit, offsets = output[:, 0], output[:, 1], output[:, 2:4]
    fg, heat, offset_target = target[:, 0], target[:, 1], target[:, 2:4]
    fg_loss = nn.functional.binary_cross_entropy_with_logits(fg_logit, fg)
    centre_loss = nn.functional.mse_loss(torch.sigmoid(centre_logit), heat)
    mask = (target[:, -1] if weighted else fg).unsqueeze(1)
    offset_loss = ((offsets - offset_target).abs() * mask).sum() / mask.sum().clamp(min=1.0)
    loss = fg_weight * fg_loss + HEAT_WEIGHT * centre_loss + offset_weight * offset_loss
    if output.shape[1] > 4 and target.shape[1] > 4 + weighted:
        positive = torch.tensor(BOUNDARY_POSITIVE_WEIGHT, dtype=output.dtype)
        loss = loss + BOUNDARY_WEIGHT * nn.functional.binary_cross_entropy_with_logits(
            output[:, 4], target[:, 4], pos_weight=positive)
    if output.shape[1] > 5 and target.shape[1] > 5 + weighted:
        distance = (torch.sigmoid(output[:, 5]) - target[:, 5]).abs() * fg
        loss = loss + DISTANCE_WEIGHT * distance.sum() / fg.sum().clamp(min=1.0)
    return loss
