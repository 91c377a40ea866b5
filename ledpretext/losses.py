"""Losses: the LED pretext loss and the supervised upperbound loss (pure).

Each returns `(total, parts)`: `total` carries the gradient, `parts` holds detached scalars to log
(names are stable, the training loop logs whatever is there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ledpretext.model import COS, LED_LOGIT, P_LOGIT, SIN, ModelOutput
from ledpretext.readout import Stride, normalize_p, stride_pair

Clamp = Literal["relu", "shifted"]
Parts = dict[str, Tensor]

# Added to every clamped LED weight before normalizing over LEDs. It keeps W defined where every
# clamped weight is zero (S = C = 0, or a layout with a gap of more than 180 deg between LEDs):
# such a cell then weighs all LEDs equally instead of dropping out of the loss, which would let
# the model escape the loss by predicting a degenerate heading. Negligible elsewhere.
_WEIGHT_FLOOR = 1e-6


def _as_tensor(x: Tensor | np.ndarray | Sequence[float], like: Tensor) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x).to(like)


def led_weights(
    sin: Tensor,
    cos: Tensor,
    azimuths: Tensor | np.ndarray | Sequence[float],
    clamp: Clamp = "relu",
    *,
    eps: float = 1e-6,
) -> Tensor:
    """W (B, n, h, w): how visible each LED is at each cell, given the predicted heading maps.

    W_l = cos(Psi - azimuth_l) with Psi = atan2(S, C): an LED facing azimuth a is seen head-on
    when the camera's bearing psi equals a. Computed without atan2 as
    (C cos a + S sin a) / sqrt(S^2 + C^2 + eps), which is smooth where (S, C) is near zero.
    The paper's cos(Psi + 2 pi (l - 1) / n) is this with azimuths spaced evenly; here they come
    from the robot description.

    Clamp to [0, 1]: "relu" = max(0, cos), an LED behind the robot gets zero weight (the paper);
    "shifted" = (1 + cos) / 2, every LED keeps some weight and the heading gets a gradient
    everywhere. Then W is normalized over LEDs per cell to sum to one.
    """
    a = _as_tensor(azimuths, cos).reshape(1, -1, 1, 1)
    norm = torch.sqrt(sin.square() + cos.square() + eps)[:, None]
    cosine = (cos[:, None] * torch.cos(a) + sin[:, None] * torch.sin(a)) / norm
    if clamp == "relu":
        raw = torch.relu(cosine)
    elif clamp == "shifted":
        raw = 0.5 * (1.0 + cosine)
    else:
        raise ValueError(f"clamp must be 'relu' or 'shifted', got {clamp!r}")
    raw = raw + _WEIGHT_FLOOR
    return raw / raw.sum(dim=1, keepdim=True)


def _entropy(p_n: Tensor) -> Tensor:
    """(B,) entropy [nats] of each normalized map."""
    return -(p_n * torch.log(p_n.clamp_min(1e-30))).sum(dim=(1, 2))


def check_p_blur(size: int) -> None:
    """Refuse a box that has no centre cell (even) or no cells (< 1): ValueError."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"p_blur must be an odd number of cells >= 1, got {size}")


def smooth_p(p_n: Tensor, size: int) -> Tensor:
    """P_n (B, h, w) averaged over a `size` x `size` box of cells and renormalized to sum to one
    per sample (the box is cut at the map's border). Since the box is symmetric,
    `mapsum(smooth_p(P_n) * L) = mapsum(P_n * box(L))`: a peak on one cell pays the mean loss of
    the cells around it. `size` 1 returns `p_n` itself."""
    check_p_blur(size)
    if size == 1:
        return p_n
    box = F.avg_pool2d(p_n[:, None], size, stride=1, padding=size // 2, count_include_pad=True)
    box = box[:, 0]
    return box / box.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)


def uninformed_bce(led_logit: Tensor, prior: Tensor) -> Tensor:
    """The BCE a prediction pays on average when its label is drawn from the prior (n,): what a
    cell whose LED map knows nothing of the LED pays for being confident. For a logit z it is
    `prior softplus(-z) + (1 - prior) softplus(z)`, ln 2 at z = 0 and growing with |z|."""
    q = prior.to(led_logit).reshape(1, -1, 1, 1)
    return q * F.softplus(-led_logit) + (1.0 - q) * F.softplus(led_logit)


def contrastive_mil(
    led_logit: Tensor, led_labels: Tensor, led_mask: Tensor, pairs: int, sharpness: float
) -> Tensor:
    """Multiple-instance term on pairs of frames: rows [0, pairs) of the batch are paired with
    rows [pairs, 2 pairs) (the same camera a few seconds apart, `data.contrast_partners`).

    Each LED map is pooled over its image with a normalized log-sum-exp of sharpness r (a soft
    maximum: "somewhere in this image LED l is on"). Where the pair's labels of LED l differ, the
    pooled logit of the frame whose label is on must exceed the other's:
    `softplus(-(pool_on - pool_off))`, averaged over those (pair, LED) entries. The two frames
    show nearly the same scene, so the background's contribution to both pools cancels and only
    what changed between them, the LED, can lower the term; in a pair without the peer in view
    nothing can, and its gradients on the same background cancel instead of teaching the map to
    fire on it. Moves neither P nor Psi.
    """
    cells = led_logit[: 2 * pairs].flatten(2)  # (2 pairs, n, h w)
    pooled = (torch.logsumexp(sharpness * cells, dim=2) - math.log(cells.shape[2])) / sharpness
    diff = led_labels[:pairs] - led_labels[pairs : 2 * pairs]  # +1: the first frame's is on
    use = led_mask[:pairs] & led_mask[pairs : 2 * pairs] & (diff != 0)
    if not bool(use.any()):
        return led_logit.sum() * 0.0  # keeps the graph
    margin = diff * (pooled[:pairs] - pooled[pairs : 2 * pairs])
    return F.softplus(-margin)[use].mean()


def pretext_loss(
    out: ModelOutput,
    led_labels: Tensor,
    led_mask: Tensor,
    azimuths: Tensor | np.ndarray | Sequence[float],
    *,
    clamp: Clamp = "relu",
    led_prior: Tensor | Sequence[float] | None = None,
    led_aux: float = 0.0,
    led_uniform: float = 0.0,
    led_mil: float = 0.0,
    mil_sharpness: float = 4.0,
    pairs: int = 0,
    p_blur: int = 1,
    led_names: Sequence[str] | None = None,
) -> tuple[Tensor, Parts]:
    """The paper's loss L = (1/n) sum_l mapsum(BCE(L_l, y_l) * P_n * W_l), averaged over the batch,
    with the recipe's additions (each off by default, which is the paper's loss).

    - `led_labels` (B, n) in {0, 1}; `led_mask` (B, n) bool, False for unknown labels (masked
      labels may hold NaN). A masked label's term is 0. BCE is computed from the logits.
    - P_n is the spatial softmax of P's logits; W from `led_weights(clamp)`. Both carry
      gradients: the model lowers the loss by putting P_n where the LEDs are predictable and Psi
      where the LEDs it predicts well face the camera.
    - `led_prior` (n,), the share of frames with each LED on: P and Psi then see each cell's BCE
      minus `uninformed_bce` of the same prediction (detached), i.e. how much better than its own
      confidence would pay for a random label the cell reads the LED. Without it, LED maps that
      know nothing yet are most confident on the salient robot, whose cells then cost more than
      the bland background: P is pushed off the robot, the LED maps are trained where P points,
      and the loss stays at chance (docs/notebook/2026-12-22-why-the-pretext-sat-at-chance.md).
      The LED maps' own gradient is the paper's either way.
    - `led_aux` >= 0 adds `led_aux * mean_l mapsum(BCE_l * sg(P_n))`: every LED map learns where
      P_n points, whatever W says (a heading map that starts out constant weighs one LED
      everywhere, and the other LED maps would never learn). Moves neither P nor Psi.
    - `led_uniform` >= 0 adds `led_uniform * mean_l mean_cells BCE_l`: every cell's LED map is
      trained toward the frame's labels, so where it cannot read the LED it learns to say 1/2
      instead of being confident by accident; with `led_prior` such a cell would draw P, and the
      presence score reads the maps' confidence. Moves neither P nor Psi.
    - `led_mil` >= 0 adds `led_mil * contrastive_mil(...)` over the batch's first `2 pairs` rows,
      which are `pairs` pairs of frames: the LED maps learn to fire on a lit LED before P points
      anywhere. Moves neither P nor Psi.
    - `p_blur` (odd, >= 1) smooths P_n by a `p_blur` x `p_blur` box where it weighs the cells
      (`smooth_p`), in the paper's term and the auxiliary one: a cell then pays the mean loss of
      its neighbourhood, and the LED maps learn over that neighbourhood, not only on P's peak.

    Parts: "pretext" (the paper's loss, whatever the additions; model selection and the restart
    test read it), "pretext/<led>" per LED (they sum to "pretext"), "led_aux", "led_uniform",
    "led_mil" (the terms, unweighted), and diagnostics: "p_n_entropy" [nats], "p_n_max" (mean peak mass of
    P_n), "led_bce_map" (unweighted BCE over all cells: how predictable LEDs are anywhere).
    """
    led_logit = out[LED_LOGIT]
    B, n, _, _ = led_logit.shape
    if led_labels.shape != (B, n) or led_mask.shape != (B, n):
        raise ValueError(
            f"led_labels {tuple(led_labels.shape)} and led_mask {tuple(led_mask.shape)} "
            f"must be (B, n) = {(B, n)}"
        )
    azimuths = _as_tensor(azimuths, led_logit)
    if azimuths.numel() != n:
        raise ValueError(f"got {azimuths.numel()} LED azimuths for {n} LED maps")
    if min(led_aux, led_uniform, led_mil) < 0 or not mil_sharpness > 0:
        raise ValueError(
            f"need led_aux, led_uniform, led_mil >= 0 and mil_sharpness > 0; got {led_aux}, "
            f"{led_uniform}, {led_mil}, {mil_sharpness}"
        )
    if not 0 <= 2 * pairs <= B:
        raise ValueError(f"{pairs} pairs do not fit a batch of {B}")
    mask = led_mask.to(torch.bool)
    y = torch.where(mask, led_labels.to(led_logit.dtype), 0.0)  # NaN in unknown labels stays out
    bce = F.binary_cross_entropy_with_logits(
        led_logit, y[:, :, None, None].expand_as(led_logit), reduction="none"
    )
    p_n = normalize_p(out[P_LOGIT])
    p_w = smooth_p(p_n, p_blur)  # the cells' weights in the loss
    W = led_weights(out[SIN], out[COS], azimuths, clamp)
    known = mask[:, :, None, None].to(bce.dtype)
    paper = (bce * p_w[:, None] * W * known).sum(dim=(2, 3)).mean(dim=0) / n  # (n,)
    if led_prior is None:
        total = paper.sum()
    else:
        prior = _as_tensor(led_prior, led_logit)
        if prior.numel() != n:
            raise ValueError(f"got {prior.numel()} LED priors for {n} LED maps")
        gain = bce - uninformed_bce(led_logit, prior).detach()
        total = (gain * p_w[:, None] * W * known).sum(dim=(1, 2, 3)).mean() / n
    aux = (bce * p_w.detach()[:, None] * known).sum(dim=(1, 2, 3)).mean() / n
    if led_aux > 0:
        total = total + led_aux * aux
    uniform = (bce * known).mean(dim=(2, 3)).sum(dim=1).mean() / n
    if led_uniform > 0:
        total = total + led_uniform * uniform
    mil = contrastive_mil(led_logit, y, mask, pairs, mil_sharpness) if pairs else aux * 0.0
    if led_mil > 0:
        total = total + led_mil * mil

    names = list(led_names) if led_names is not None else [str(i) for i in range(n)]
    with torch.no_grad():
        parts: Parts = {
            "pretext": paper.sum(),
            "led_aux": aux.detach(),
            "led_uniform": uniform.detach(),
            "led_mil": mil.detach(),
        }
        parts.update({f"pretext/{name}": paper[i] for i, name in enumerate(names)})
        parts["p_n_entropy"] = _entropy(p_n).mean()
        parts["p_n_max"] = p_n.flatten(1).amax(dim=1).mean()
        cells = mask[:, :, None, None].expand_as(bce)
        parts["led_bce_map"] = bce[cells].mean() if cells.any() else bce.new_zeros(())
    return total, parts


def position_target(
    u: Tensor, v: Tensor, shape: tuple[int, int], stride: Stride, diameter: float = 20.0
) -> Tensor:
    """(B, h, w) target map: a disc of `diameter` [input px] at (u, v), average-pooled by the stride.

    As the reference code: the disc is drawn on the input-pixel grid (pixel (y, x) is inside when
    its centre (x + .5, y + .5) is within diameter / 2 of (u, v)), then each output cell takes the
    share of its stride x stride pixels that are inside. Values are in [0, 1]; the map sums to
    about pi (d/2)^2 / (sx sy) when the disc lies inside the image. NaN (u, v) (robot not visible)
    gives an all-zero map. Scale `diameter` with the input size (20 px is for 640x360).
    """
    h, w = shape
    sy, sx = stride_pair(stride)
    u = u.to(torch.float32).reshape(-1, 1, 1)
    v = v.to(torch.float32).reshape(-1, 1, 1)
    x = torch.arange(w * sx, device=u.device, dtype=torch.float32).reshape(1, 1, -1) + 0.5
    y = torch.arange(h * sy, device=u.device, dtype=torch.float32).reshape(1, -1, 1) + 0.5
    inside = ((x - u).square() + (y - v).square() <= (diameter / 2) ** 2).to(torch.float32)
    return F.avg_pool2d(inside[:, None], kernel_size=(sy, sx), stride=(sy, sx))[:, 0]


def upperbound_loss(
    out: ModelOutput,
    u: Tensor,
    v: Tensor,
    psi: Tensor,
    visible: Tensor,
    stride: Stride,
    *,
    disc_diameter_px: float = 20.0,
) -> tuple[Tensor, Parts]:
    """Supervised loss with (u, v, psi) labels: position-map BCE + heading loss, visible samples.

    - Position: BCE (from logits) of the P map against `position_target`, mean over cells, then
      over visible samples.
    - Heading: squared error between the P_n-weighted vector (sum P_n C, sum P_n S) and
      (cos psi, sin psi), with P_n detached: the readout's weighting, without letting the heading
      term drag P's peak to the cells where heading reads best (a cell off the robot at every
      distance when it could; docs/method.md). Chosen over 1 - cos(atan2(...) - psi) because it
      needs no atan2, whose gradient blows up where the vector is short; for a unit vector it
      equals 2 (1 - cos(err)), and it also pulls the vector's length to one.
    - With no visible sample both terms are zeros that keep the graph.

    Parts: "upperbound" (= total), "position", "heading", "n_visible".
    """
    p_logit = out[P_LOGIT]
    _, h, w = p_logit.shape
    visible = visible.to(torch.bool)
    zero = p_logit.sum() * 0.0  # keeps a graph so backward() works on an all-invisible batch
    n_visible = int(visible.sum())
    if n_visible:
        target = position_target(u[visible], v[visible], (h, w), stride, disc_diameter_px)
        position_loss = F.binary_cross_entropy_with_logits(p_logit[visible], target.to(p_logit))
        p_n = normalize_p(p_logit[visible]).detach()
        c = (p_n * out[COS][visible]).sum(dim=(1, 2))
        s = (p_n * out[SIN][visible]).sum(dim=(1, 2))
        psi_v = psi[visible].to(p_logit)
        heading_loss = ((c - torch.cos(psi_v)).square() + (s - torch.sin(psi_v)).square()).mean()
    else:
        position_loss = heading_loss = zero
    total = position_loss + heading_loss
    parts: Parts = {
        "upperbound": total.detach(),
        "position": position_loss.detach(),
        "heading": heading_loss.detach(),
        "n_visible": torch.tensor(float(n_visible)),
    }
    return total, parts


__all__ = [
    "contrastive_mil",
    "led_weights",
    "position_target",
    "pretext_loss",
    "smooth_p",
    "uninformed_bce",
    "upperbound_loss",
]
