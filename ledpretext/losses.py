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

from ledpretext.model import COS, LED_LOGIT, P_LOGIT, SIN, ModelOutput, P
from ledpretext.readout import PNorm, Stride, normalize_p, stride_pair

Clamp = Literal["relu", "shifted"]
HeadingWeight = Literal["pred", "detached", "target"]
MaskedLabels = Literal["impute", "drop"]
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


def pretext_loss(
    out: ModelOutput,
    led_labels: Tensor,
    led_mask: Tensor,
    azimuths: Tensor | np.ndarray | Sequence[float],
    *,
    clamp: Clamp = "relu",
    p_norm: PNorm = "softmax",
    temperature: float = 1.0,
    heading_mix: float = 1.0,
    led_aux: float = 0.0,
    led_mil: float = 0.0,
    mil_sharpness: float = 4.0,
    sample_weight: Tensor | None = None,
    led_names: Sequence[str] | None = None,
    masked: MaskedLabels = "drop",
    p_blur: int = 1,
) -> tuple[Tensor, Parts]:
    """The paper's loss L = (1/n) sum_l mapsum(BCE(L_l, y_l) * P_n * W_l), averaged over the batch.

    - `led_labels` (B, n) in {0, 1}; `led_mask` (B, n) bool, False for unknown labels (masked
      labels may hold NaN). With `masked="drop"` (default) its term is 0, so a cell whose Psi
      points at the unknown LED has the lowest loss: Psi and P are pulled toward it, frame by
      frame. With `"impute"` its BCE is, per cell, the mean BCE of the frame's known labels
      there, without gradient: its LED map learns nothing and in W it weighs like an average
      LED. Step (d) of docs/audits.md measured both on fine-tunings with an exclusion list: no
      difference beyond the seeds' spread. A frame without any known label adds nothing.
    - BCE is computed from the logits (stable where sigmoid saturates).
    - P_n from `normalize_p(p_norm)`; W from `led_weights(clamp)`. Both carry gradients: the model
      lowers the loss by putting P_n where the LEDs are predictable and Psi where the LEDs it
      predicts well face the camera.
    - `heading_mix` in [0, 1] blends W from uniform (1/n for every LED: position only, Psi gets no
      gradient) to the cosine weights (1, the paper's loss). The training schedule ramps it up
      after the position map has found the robot (docs/method.md, "Position first, heading
      second"): with cosine weights from the start, a heading map that starts out constant weighs
      one or two LEDs everywhere, the other LED maps never learn, and neither P nor Psi can leave
      chance.
    - `led_aux` >= 0 adds `led_aux * mean_l mapsum(BCE_l * sg(P_n))`: every LED map learns where
      P_n points, whatever W says. P_n is detached, so the term moves neither P nor Psi. Without
      it, W computed from a heading map that starts out nearly constant weighs one LED
      everywhere, the other LED maps never learn, and Psi never turns toward them: the heading
      stays constant (docs/method.md, "The auxiliary LED term"). 0 = the paper's loss.
    - `led_mil` >= 0 adds `led_mil * mean_l BCE(LSE_r(L_l), y_l)`: each LED map pooled over the
      image with a log-sum-exp of sharpness r = `mil_sharpness` (a soft maximum: "somewhere in
      this image LED l is on") against the frame's label, multiple-instance learning from the
      same LED labels. Its gradient goes to the few cells that respond most, so the LED maps learn
      to fire on lit LEDs long before P_n points anywhere (docs/method.md, "The MIL term").
      It does not involve P or Psi. 0 = the paper's loss.
    - `sample_weight` (B,) gives a weighted batch mean (e.g. to balance robots); default uniform.
    - `p_blur` (odd, >= 1) smooths P_n by a `p_blur` x `p_blur` box before it weighs the cells
      (`smooth_p`), in the paper's term and the auxiliary one: a cell then pays the mean loss of
      its neighbourhood, and the LED maps learn over that neighbourhood, not only on P's peak
      (docs/method.md, "Smoothing P_n in the loss"). 1 = the paper's loss.

    Parts: "pretext" (the paper's loss; `total` = "pretext" + led_aux * "led_aux"), "pretext/<led>"
    per LED (they sum to "pretext"), "led_aux" (the auxiliary term, unweighted), and free
    diagnostics: "p_n_entropy" [nats] and "p_n_max" (mean peak mass of P_n; localization),
    "led_bce_map" (unweighted BCE over all cells: how predictable LEDs are anywhere).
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
    mask = led_mask.to(torch.bool)
    y = torch.where(mask, led_labels.to(led_logit.dtype), 0.0)  # NaN in unknown labels stays out
    bce = F.binary_cross_entropy_with_logits(
        led_logit, y[:, :, None, None].expand_as(led_logit), reduction="none"
    )
    p_n = normalize_p(out[P_LOGIT], out[P], p_norm, temperature=temperature)
    p_w = smooth_p(p_n, p_blur)  # the cells' weights in the loss
    if not 0.0 <= heading_mix <= 1.0:
        raise ValueError(f"heading_mix must be in [0, 1], got {heading_mix}")
    W = led_weights(out[SIN], out[COS], azimuths, clamp)
    if heading_mix < 1.0:
        W = heading_mix * W + (1.0 - heading_mix) / n
    if masked == "impute":
        known4 = mask[:, :, None, None].to(bce.dtype)
        count = known4.sum(dim=1)  # (B, 1, 1): known labels per frame
        mean_known = ((bce * known4).sum(dim=1) / count.clamp_min(1.0)).detach()  # (B, h, w)
        filled = torch.where(known4.bool(), bce, mean_known[:, None])
        any_known = mask.any(dim=1, keepdim=True).to(bce.dtype)  # (B, 1)
        per_led = (filled * p_w[:, None] * W).sum(dim=(2, 3)) * any_known / n  # (B, n)
    elif masked == "drop":
        per_led = (bce * p_w[:, None] * W).sum(dim=(2, 3)) * mask / n  # (B, n)
    else:
        raise ValueError(f"masked must be 'impute' or 'drop', got {masked!r}")

    weight = torch.ones(B).to(led_logit) if sample_weight is None else sample_weight.to(led_logit)
    weight = weight / weight.sum().clamp_min(1e-12)
    per_led_mean = (per_led * weight[:, None]).sum(dim=0)  # (n,)
    total = per_led_mean.sum()
    if led_aux < 0:
        raise ValueError(f"led_aux must be >= 0, got {led_aux}")
    aux = total.new_zeros(())
    if led_aux > 0:
        aux_per_led = (bce * p_w.detach()[:, None]).sum(dim=(2, 3)) * mask  # (B, n)
        aux = (aux_per_led.sum(dim=1) / n * weight).sum()
        total = total + led_aux * aux
    if led_mil < 0 or not mil_sharpness > 0:
        raise ValueError(f"need led_mil >= 0 and mil_sharpness > 0, got {led_mil}, {mil_sharpness}")
    mil = total.new_zeros(())
    if led_mil > 0:
        cells = led_logit.flatten(2)  # (B, n, h*w)
        # Normalized LSE: between the mean (r -> 0) and the max (r -> inf) of the cell logits.
        pooled = (
            torch.logsumexp(mil_sharpness * cells, dim=2) - math.log(cells.shape[2])
        ) / mil_sharpness
        mil_bce = F.binary_cross_entropy_with_logits(pooled, y, reduction="none") * mask
        mil = (mil_bce.sum(dim=1) / n * weight).sum()
        total = total + led_mil * mil

    names = list(led_names) if led_names is not None else [str(i) for i in range(n)]
    with torch.no_grad():
        parts: Parts = {
            "pretext": (total - led_aux * aux - led_mil * mil).detach(),
            "led_aux": aux.detach(),
            "led_mil": mil.detach(),
        }
        parts.update({f"pretext/{name}": per_led_mean[i].detach() for i, name in enumerate(names)})
        parts["p_n_entropy"] = _entropy(p_n).mean()
        parts["p_n_max"] = p_n.flatten(1).amax(dim=1).mean()
        known = mask[:, :, None, None].expand_as(bce)
        parts["led_bce_map"] = bce[known].mean() if known.any() else bce.new_zeros(())
    return total, parts


def flip_consistency(
    out: ModelOutput, mirrored: ModelOutput, p_norm: PNorm = "softmax"
) -> tuple[Tensor, Parts]:
    """Disagreement between the maps of images (`out`) and of their mirror images (`mirrored`,
    the same samples in the same order), mirrored back; a pretext term that needs no pose label.

    Nothing in the pretext loss says *where* on the robot P should peak: any cell whose receptive
    field sees the LEDs satisfies it, and the runs settle on a cell or two beside the body centre,
    by the same amount at every distance (docs/results.md). Flip augmentation does not remove that
    bias: "one cell left of the robot" is as good in a mirrored image as in the original. Asking
    P_n(x) to equal the mirror of P_n(mirror x) does: a place fixed by the image's left or right
    cannot satisfy both, a place fixed by the robot's own shape can. Heading mirrors as psi -> -psi,
    so C(x) should equal the mirrored C and S(x) the negated mirrored S.

    Terms, averaged over the batch: "flip_p", the Jensen-Shannon divergence of the two P_n (in
    [0, ln 2]); "flip_heading", the squared difference of the heading vectors (C, S) weighted by
    the mean of the two P_n (in [0, 8]). Total = flip_p + flip_heading / 8: both in [0, ~1].
    """
    a = normalize_p(out[P_LOGIT], out[P], p_norm)
    b = normalize_p(mirrored[P_LOGIT].flip(-1), mirrored[P].flip(-1), p_norm)
    m = 0.5 * (a + b)
    tiny = 1e-12

    def kl_to_m(p: Tensor) -> Tensor:
        return (p * (torch.log(p + tiny) - torch.log(m + tiny))).sum(dim=(1, 2))

    js = 0.5 * (kl_to_m(a) + kl_to_m(b))
    dc = out[COS] - mirrored[COS].flip(-1)
    ds = out[SIN] + mirrored[SIN].flip(-1)
    heading = (m * (dc.square() + ds.square())).sum(dim=(1, 2))
    total = js.mean() + heading.mean() / 8
    return total, {"flip_p": js.mean().detach(), "flip_heading": heading.mean().detach()}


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
    p_norm: PNorm = "softmax",
    temperature: float = 1.0,
    heading_weight: HeadingWeight = "detached",
    heading_factor: float = 1.0,
    negatives: bool = False,
) -> tuple[Tensor, Parts]:
    """Supervised loss with (u, v, psi) labels: position-map BCE + heading_factor * heading loss.

    - Position: BCE (from logits) of the P map against `position_target`, mean over cells, then
      over visible samples. `negatives=True` also trains frames without a visible robot toward an
      all-zero map (the reference trains on visible frames; off by default).
    - Heading: squared error between the P_n-weighted vector (sum P_n C, sum P_n S) and
      (cos psi, sin psi). Chosen over 1 - cos(atan2(...) - psi) because it needs no atan2, whose
      gradient blows up where the vector is short; for a unit vector it equals 2 (1 - cos(err)),
      and it also pulls the vector's length to one (confident maps). P_n comes from the prediction
      (`heading_weight="pred"`, the readout's weighting; the gradient also reaches P; `"detached"`:
      the same weights, but the heading loss does not move P: with "pred" it pulls P's peak
      toward the cells where heading reads best, a one-cell bias measured in docs/results.md) or
      from the normalized target disc (`"target"`, trains the heading maps at the robot only; a visible
      robot whose disc falls off the output grid then gives a constant loss of 1).
    - Only visible samples count; with none visible both terms are zeros that keep the graph.

    Parts: "upperbound" (= total), "position", "heading", "n_visible".
    """
    p_logit = out[P_LOGIT]
    _, h, w = p_logit.shape
    visible = visible.to(torch.bool)
    zero = p_logit.sum() * 0.0  # keeps a graph so backward() works on an all-invisible batch
    n_visible = int(visible.sum())

    rows = torch.ones_like(visible) if negatives else visible
    if rows.any():
        # Non-visible rows get NaN coordinates -> an all-zero target.
        nan = torch.full_like(u, float("nan"))
        target = position_target(
            torch.where(visible, u, nan)[rows],
            torch.where(visible, v, nan)[rows],
            (h, w),
            stride,
            disc_diameter_px,
        )
        position_loss = F.binary_cross_entropy_with_logits(p_logit[rows], target.to(p_logit))
    else:
        position_loss = zero

    if n_visible:
        if heading_weight in ("pred", "detached"):
            p_n = normalize_p(p_logit[visible], out[P][visible], p_norm, temperature=temperature)
            if heading_weight == "detached":
                p_n = p_n.detach()
        elif heading_weight == "target":
            disc = position_target(u[visible], v[visible], (h, w), stride, disc_diameter_px)
            p_n = (disc / disc.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)).to(p_logit)
        else:
            raise ValueError(
                f"heading_weight must be 'pred', 'detached' or 'target', got {heading_weight!r}"
            )
        c = (p_n * out[COS][visible]).sum(dim=(1, 2))
        s = (p_n * out[SIN][visible]).sum(dim=(1, 2))
        psi_v = psi[visible].to(p_logit)
        heading_loss = ((c - torch.cos(psi_v)).square() + (s - torch.sin(psi_v)).square()).mean()
    else:
        heading_loss = zero

    total = position_loss + heading_factor * heading_loss
    parts: Parts = {
        "upperbound": total.detach(),
        "position": position_loss.detach(),
        "heading": heading_loss.detach(),
        "n_visible": torch.tensor(float(n_visible)),
    }
    return total, parts
