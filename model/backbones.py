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

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


#: Feature maps of at most this many cells are pooled by :func:`_roi_align_small`; larger ones
#: by torchvision's ``roi_align`` (whose cost does not grow with the map).
SMALL_MAP_CELLS = 1024


def _rois(boxes: torch.Tensor) -> torch.Tensor:
    """``(B, P, 4)`` padded boxes -> ``(B*P, 5)`` rois with the batch index in column 0."""
    b, p, _ = boxes.shape
    idx = torch.arange(b, device=boxes.device, dtype=boxes.dtype).repeat_interleave(p)
    return torch.cat([idx[:, None], boxes.reshape(b * p, 4)], dim=1)


def _axis_weights(start: torch.Tensor, end: torch.Tensor, size: int, out: int,
                  sampling: int) -> torch.Tensor:
    """``(B, P, out, size)``: for each output bin along one axis, the weight of each map cell.

    torchvision's ``roi_align(aligned=True)`` along one axis: ``out * sampling`` sample points
    evenly inside ``[start, end)`` (map coordinates, half-pixel shifted); a point beyond one cell
    outside the map counts 0; otherwise it is clamped into ``[0, size − 1]`` and split linearly
    between its two neighbouring cells; a bin is the mean of its ``sampling`` points.
    """
    n = out * sampling
    t = (torch.arange(n, device=start.device, dtype=start.dtype) + 0.5) / n
    v = start[..., None] + (end - start)[..., None] * t  # (B, P, n)
    inside = ((v >= -1) & (v <= size)).to(v.dtype)
    v = v.clamp(0, size - 1)
    lo = v.floor()
    frac = (v - lo) * inside
    lo = lo.long()
    hi = (lo + 1).clamp(max=size - 1)
    w = torch.zeros(*v.shape, size, device=v.device, dtype=v.dtype)
    w.scatter_add_(-1, lo[..., None], (inside - frac)[..., None])
    w.scatter_add_(-1, hi[..., None], frac[..., None])
    return w.reshape(*v.shape[:-1], out, sampling, size).mean(-2)


def _roi_align_small(fmap: torch.Tensor, boxes: torch.Tensor, out: int, scale: float,
                     sampling: int) -> torch.Tensor:
    """``roi_align(fmap, _rois(boxes), out, scale, sampling, aligned=True)`` as ``(B, P, C·out²)``,
    computed as one batched matrix product.

    Bilinear sampling is separable, so each box's ``out × out`` bins are a fixed ``(out², H·W)``
    weight matrix (the outer product of the two axes' :func:`_axis_weights`) applied to the
    flattened map; its gradient is the transposed product. On the tiny model's 6×10 maps this is
    ~6× faster forward + backward than torchvision's CPU kernel, whose backward scatters one
    sample at a time (``tests/test_model.py::test_box_features_equal_torchvision_roi_align`` checks
    both against each other).
    """
    b, c, h, w = fmap.shape
    p = boxes.shape[1]
    with torch.no_grad():  # the weights depend on the boxes only, which get no gradient
        x1, y1, x2, y2 = (boxes.to(fmap.dtype) * scale - 0.5).unbind(-1)
        wy = _axis_weights(y1, y2, h, out, sampling)
        wx = _axis_weights(x1, x2, w, out, sampling)
        m = (wy[:, :, :, None, :, None] * wx[:, :, None, :, None, :]).reshape(
            b, p * out * out, h * w)
    pooled = torch.bmm(m, fmap.reshape(b, c, h * w).transpose(1, 2))  # (B, P·out², C)
    return pooled.reshape(b, p, out * out, c).transpose(2, 3).reshape(b, p, c * out * out)


def box_features(fmap: torch.Tensor, boxes: torch.Tensor, out: int, scale: float,
                 sampling: int = 2) -> torch.Tensor:
    """``(B, P, C·out²)`` RoIAlign (``aligned=True``) of padded ``boxes`` (input pixels) on
    ``fmap``: :func:`_roi_align_small` for maps of at most :data:`SMALL_MAP_CELLS` cells,
    torchvision's ``roi_align`` for larger ones (same values up to float rounding)."""
    b, p, _ = boxes.shape
    if fmap.shape[-2] * fmap.shape[-1] <= SMALL_MAP_CELLS:
        return _roi_align_small(fmap, boxes, out, scale, sampling)
    from torchvision.ops import roi_align  # imported here: torchvision.ops takes seconds to load

    loc = roi_align(fmap, _rois(boxes), output_size=out, spatial_scale=scale,
                    sampling_ratio=sampling, aligned=True)
    return loc.reshape(b, p, -1)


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
        # channels-last: oneDNN's CPU convolutions of this size run ~1.3x faster forward + backward
        x = (images - 0.5).contiguous(memory_format=torch.channels_last)
        fmap = self.body(x)  # (B, C, H/16, W/16)
        glob = F.adaptive_avg_pool2d(fmap, self.grid)  # (B, C, gh, gw)
        return glob, box_features(fmap, boxes, self.box_pool, 1.0 / self.stride)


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
