"""The object-induced network (OIA, CVPR '20) with an evidential or a BCE head (HRI '24).

Structure, shapes for batch ``B``, ``P`` candidate boxes, hidden width ``h``::

    extractor(images, boxes) -> global_map (B, C, gh, gw), box_feats (B, P, D)     [frozen or not]
    global_net(global_map)             -> g (B, h)
    local_net([box_feats, box geometry]) -> l (B, P, h)
    selector_j([g, l_i])               -> score (B, P); top-k kept; w = softmax over the k
    local_j = sum_i w_i l_i             -> (B, h)                     (the selector learns via w)
    head_j([g, local_j])               -> raw (B, 25 * n_out)

With ``separate_selectors`` (SP) there is one selector and head per action, and label ``l`` is
read from the head of ``route[l]`` (its action group); otherwise there is one of each. In the
public OIA code the selector's scores only sort the boxes, so it never receives a gradient; here
the kept boxes are weighted by the softmax of their scores.
"""

from __future__ import annotations

import torch
from torch import nn

from bddoia_tools.labels import N_ACTIONS, N_LABELS
from bddoia_tools.model.config import ModelConfig, label_route  # noqa: F401 (re-exported)
from bddoia_tools.model.heads import get_head


class OIANet(nn.Module):
    """Extractor + global/local nets + selector(s) + head(s); see the module docstring."""

    def __init__(self, cfg: ModelConfig, extractor: nn.Module):
        super().__init__()
        self.cfg = cfg
        self.head_kind = get_head(cfg.head)(cfg.evidence)  # what ``raw`` means (model/heads.py)
        self.extractor = extractor
        h = cfg.hidden
        c, (gh, gw) = extractor.channels, extractor.grid
        gc = max(8, h // 4)
        self.global_net = nn.Sequential(
            nn.Conv2d(c, gc, 1), nn.ReLU(inplace=True), nn.Flatten(),
            nn.Linear(gc * gh * gw, h), nn.ReLU(inplace=True),
        )
        self.local_net = nn.Sequential(nn.Linear(extractor.box_dim + 4, h), nn.ReLU(inplace=True))
        n_sel = N_ACTIONS if cfg.separate_selectors else 1
        self.selectors = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * h, h // 2), nn.ReLU(inplace=True), nn.Linear(h // 2, 1))
            for _ in range(n_sel)
        )
        self.heads = nn.ModuleList(
            nn.Sequential(
                nn.Dropout(cfg.dropout), nn.Linear(2 * h, h), nn.ReLU(inplace=True),
                nn.Dropout(cfg.dropout), nn.Linear(h, N_LABELS * cfg.n_out),
            )
            for _ in range(n_sel)
        )
        self.register_buffer("route", torch.tensor(cfg.route, dtype=torch.long), persistent=False)
        w, hh = cfg.image_size
        self.register_buffer("box_scale", torch.tensor([w, hh, w, hh], dtype=torch.float32),
                             persistent=False)

    def trainable_state_keys(self) -> list[str]:
        return [k for k, v in self.named_parameters() if v.requires_grad]

    def forward(self, boxes: torch.Tensor, mask: torch.Tensor, images: torch.Tensor | None = None,
                global_map: torch.Tensor | None = None,
                box_feats: torch.Tensor | None = None) -> dict:
        """Run from images ``(B, 3, H, W)`` RGB in [0, 1] or from extracted (cached) features.

        Args:
            boxes: ``(B, P, 4)`` candidate boxes in input pixels (padded); mask: ``(B, P)``.
            images: the input images, or None when ``global_map``/``box_feats`` are given.
        """
        if images is not None:
            if self.extractor.frozen:
                with torch.no_grad():
                    global_map, box_feats = self.extractor(images, boxes)
            else:
                global_map, box_feats = self.extractor(images, boxes)
        elif global_map is None or box_feats is None:
            raise ValueError("give images, or global_map and box_feats")
        return self.forward_features(global_map, box_feats, boxes, mask)

    def forward_features(self, global_map: torch.Tensor, box_feats: torch.Tensor,
                         boxes: torch.Tensor, mask: torch.Tensor) -> dict:
        """Run from extracted (e.g. cached) features; returns ``raw``, selector weights, picks.

        ``raw`` is ``(B, 25, 2)`` for the EDL head and ``(B, 25)`` for BCE;
        ``selector_weights``/``selected`` are ``(B, n_selectors, k)``.
        """
        global_map = global_map.float()
        box_feats = box_feats.float()
        mask = mask.bool()
        g = self.global_net(global_map)  # (B, h)
        geom = boxes.float() / self.box_scale  # (B, P, 4) in [0, 1]
        loc = self.local_net(torch.cat([box_feats, geom], dim=-1))  # (B, P, h)
        b, p, h = loc.shape
        k = min(self.cfg.top_k, p)
        g_rep = g[:, None, :].expand(b, p, h)
        outs, weights, picks = [], [], []
        for selector, head in zip(self.selectors, self.heads, strict=True):
            score = selector(torch.cat([g_rep, loc], dim=-1)).squeeze(-1)  # (B, P)
            # the lowest value of score's dtype: float16 under autocast cannot hold -1e9
            score = score.masked_fill(~mask, torch.finfo(score.dtype).min)
            top, idx = score.topk(k, dim=1)  # (B, k)
            valid = torch.gather(mask, 1, idx).to(loc.dtype)
            w = torch.softmax(top, dim=1) * valid  # padded boxes weigh 0
            chosen = torch.gather(loc, 1, idx[..., None].expand(b, k, h))  # (B, k, h)
            local = (w[..., None] * chosen).sum(dim=1)  # (B, h)
            outs.append(head(torch.cat([g, local], dim=-1)).view(b, N_LABELS, self.cfg.n_out))
            weights.append(w)
            picks.append(idx)
        if len(outs) == 1:
            raw = outs[0]
        else:
            stacked = torch.stack(outs, dim=1)  # (B, n_sel, 25, n_out)
            sel = self.route.view(1, 1, N_LABELS, 1).expand(b, 1, N_LABELS, self.cfg.n_out)
            raw = torch.gather(stacked, 1, sel).squeeze(1)
        if self.cfg.n_out == 1:
            raw = raw.squeeze(-1)
        return {"raw": raw, "selector_weights": torch.stack(weights, 1),
                "selected": torch.stack(picks, 1)}

    # -- the head's views of ``raw`` (model/heads.py) ---------------------------------------
    def objective(self, raw: torch.Tensor, y: torch.Tensor, epoch: int, settings=None, *,
                  sample_weight: torch.Tensor | None = None):
        """``(batch loss, per-sample loss)`` for this model's head (see ``Head.objective``;
        ``settings``: an instance of the head's ``objective_type``)."""
        return self.head_kind.objective(raw, y, epoch, settings, sample_weight=sample_weight)

    def outputs(self, raw: torch.Tensor):
        """``(alpha, beta, p)``; alpha/beta are None for a head without evidence (BCE)."""
        return self.head_kind.outputs(raw)


# -- SP: per-action copies ---------------------------------------------------------------
#: Parameter prefixes that SP holds once per action (the selector and head of each).
SP_PREFIXES = ("selectors.", "heads.")


def spread_copies(state: dict, n_copies: int, scale: float, seed: int) -> dict:
    """Copy the single selector/head of a phase-1 ``state`` into ``n_copies`` SP copies.

    Copy ``j`` gets ``θ + scale · std(θ) · ε_j`` per tensor (``ε_j`` standard normal from a
    generator seeded by ``(seed, j)``; copy 0 is perturbed too, so no action keeps the shared
    start): identical copies receive different gradients only through their labels, and at the
    paper's phase-2 lr they barely separate; the perturbation lets them diverge from the start.
    ``scale = 0`` gives exact copies. Tensors that are not floating point are copied as is.
    """
    out = {k: v for k, v in state.items() if not k.startswith(SP_PREFIXES)}
    for k, v in state.items():
        if not k.startswith(("selectors.0.", "heads.0.")):
            continue
        for j in range(n_copies):
            t = v.clone()
            if scale > 0 and t.is_floating_point() and t.numel() > 1:
                g = torch.Generator().manual_seed(int(seed) * 1009 + j)
                eps = torch.randn(t.shape, generator=g, dtype=t.dtype)
                t = t + scale * float(t.std()) * eps
            out[k.replace(".0.", f".{j}.", 1)] = t
    return out


def selector_spread(state: dict) -> float:
    """How far the SP copies are apart: the mean over pairs ``i < j`` of
    ``‖θ_i − θ_j‖ / mean_k ‖θ_k‖`` over each copy's selector + head parameters (0 for one
    selector or identical copies)."""
    copies: dict[int, list[torch.Tensor]] = {}
    for k in sorted(state):
        if k.startswith(SP_PREFIXES) and state[k].is_floating_point():
            j = int(k.split(".")[1])
            copies.setdefault(j, []).append(state[k].detach().double().flatten().cpu())
    if len(copies) < 2:
        return 0.0
    vecs = [torch.cat(copies[j]) for j in sorted(copies)]
    norm = float(torch.stack([v.norm() for v in vecs]).mean())
    dists = [float((vecs[i] - vecs[j]).norm()) for i in range(len(vecs))
             for j in range(i + 1, len(vecs))]
    return float(sum(dists) / len(dists) / max(norm, 1e-12))
