"""Feature extractors: global feature maps and per-box features from images.

An extractor maps ``images (B, 3, H, W)`` (RGB in [0, 1]) and ``boxes (B, P, 4)`` (pixels of the
resized image, padded) to ``global_map (B, C, gh, gw)`` and ``box_feats (B, P, D)``. When it is
frozen, its outputs are what the feature cache stores (pipelines/features.py).
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _rois(boxes: torch.Tensor) -> torch.Tensor:
    """``(B, P, 4)`` padded boxes -> ``(B*P, 5)`` rois with the batch index in column 0."""
    b, p, _ = boxes.shape
    idx = torch.arange(b, device=boxes.device, dtype=boxes.dtype).repeat_interleave(p)
    return torch.cat([idx[:, None], boxes.reshape(b * p, 4)], dim=1)


class Extractor(nn.Module):
    """Base class; subclasses set ``channels``, ``box_dim``, ``grid`` and ``frozen``."""

    channels: int
    box_dim: int
    grid: tuple[int, int]
    frozen: bool

    def train(self, mode: bool = True):
        # a frozen extractor stays in eval mode (its normalisation statistics never move)
        return super().train(mode and not self.frozen)

    def freeze(self) -> None:
        self.frozen = True
        for prm in self.parameters():
            prm.requires_grad_(False)
        self.eval()


class TinyExtractor(Extractor):
    """A 4-stage CNN (stride 16) with GroupNorm, small enough to train on a CPU.

    GroupNorm rather than BatchNorm so that results do not depend on how a batch is split across
    DistributedDataParallel processes.
    """

    def __init__(self, width: int = 32, grid: tuple[int, int] = (3, 5), box_pool: int = 2,
                 frozen: bool = False):
        super().__init__()
        chans = (3, width // 2, width, width * 2, width * 2)
        layers: list[nn.Module] = []
        for cin, cout in itertools.pairwise(chans):
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(4, cout),
                       nn.ReLU(inplace=True)]
        self.body = nn.Sequential(*layers)
        self.stride = 16
        self.channels = chans[-1]
        self.box_pool = box_pool
        self.box_dim = chans[-1] * box_pool * box_pool
        self.grid = tuple(grid)
        self.frozen = False
        if frozen:
            self.freeze()

    def forward(self, images: torch.Tensor, boxes: torch.Tensor):
        fmap = self.body(images - 0.5)  # (B, C, H/16, W/16)
        glob = F.adaptive_avg_pool2d(fmap, self.grid)  # (B, C, gh, gw)
        b, p, _ = boxes.shape
        loc = roi_align(fmap, _rois(boxes), output_size=self.box_pool,
                        spatial_scale=1.0 / self.stride, sampling_ratio=2, aligned=True)
        return glob, loc.reshape(b, p, self.box_dim)


class R50FPNExtractor(Extractor):
    """The frozen Faster R-CNN ResNet-50-FPN of the OIA model.

    Global features: FPN level ``'3'`` (stride 32) pooled to ``grid``; local features: the
    detector's own MultiScaleRoIAlign + two-layer box head (1024-d per box), as in OIA.
    """

    def __init__(self, detector, grid: tuple[int, int] = (3, 5)):
        super().__init__()
        self.backbone = detector.backbone
        self.box_roi_pool = detector.roi_heads.box_roi_pool
        self.box_head = detector.roi_heads.box_head
        self._detector_ref = (detector,)  # a tuple: not a registered submodule (no duplicate keys)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.channels = self.backbone.out_channels
        self.box_dim = self.box_head.fc7.out_features
        self.grid = tuple(grid)
        self.frozen = False
        self.freeze()

    @property
    def detector(self):
        return self._detector_ref[0]

    def forward(self, images: torch.Tensor, boxes: torch.Tensor):
        x = (images - self.mean) / self.std
        feats = self.backbone(x)
        glob = F.adaptive_avg_pool2d(feats["3"], self.grid)
        b, p, _ = boxes.shape
        h, w = images.shape[-2:]
        pooled = self.box_roi_pool(feats, list(boxes.unbind(0)), [(h, w)] * b)
        loc = self.box_head(pooled)  # (B*P, 1024)
        return glob, loc.reshape(b, p, self.box_dim)
