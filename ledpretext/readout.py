"""Readouts: the model's maps -> image position, viewing heading and LED probabilities (pure)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ledpretext.model import COS, LED, P_LOGIT, SIN, ModelOutput

Stride = int | tuple[int, int]  # int, or (sy, sx) [input px per output cell]


def stride_pair(stride: Stride) -> tuple[int, int]:
    """(sy, sx) of a stride given as an int or a pair."""
    return (stride, stride) if isinstance(stride, int) else (int(stride[0]), int(stride[1]))


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles [rad] to [-pi, pi) (NaN stays NaN)."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def cell_centres(
    h: int, w: int, stride: Stride, device: torch.device | None = None
) -> tuple[Tensor, Tensor]:
    """Pixel coordinates of the cell centres: u (w,), v (h,); cell (i, j) -> ((j+.5) sx, (i+.5) sy)."""
    sy, sx = stride_pair(stride)
    u = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * sx
    v = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * sy
    return u, v


def normalize_p(p_logit: Tensor) -> Tensor:
    """P_n (B, h, w): the position belief normalized to sum to one per sample, as the spatial
    softmax of P's logits. The paper writes P / sum(P); a sigmoid never reaches 0, so that map
    keeps mass on the background, while the softmax's peaks can grow without bound and its
    gradient does not vanish where sigmoid(P) saturates."""
    return torch.softmax(p_logit.flatten(1), dim=1).view_as(p_logit)


def position(p_logit: Tensor, stride: Stride, refine: bool = False) -> Tensor:
    """(B, 2) image position (u, v) [input px] of the maximum of the position logits (B, h, w).

    The argmax is taken on the logits, not on P = sigmoid(logit): float32's sigmoid rounds every
    logit above about 17 to exactly 1.0, and with the recipe's gain of 4 most frames of a trained
    Pretext model had several cells at 1.0, among which argmax took the first in row-major order
    (the top-left one; docs/notebook/2026-12-method-measurements.md). The default returns the argmax cell's centre, as the
    paper. `refine=True` replaces it with the mean of the cell centres in the 3x3 neighbourhood
    of the argmax (clipped at the border), weighted by P_n restricted to it (the softmax of those
    logits): a sub-cell estimate that stays local, so a second blob elsewhere cannot pull it.
    """
    B, h, w = p_logit.shape
    sy, sx = stride_pair(stride)
    flat_index = p_logit.flatten(1).argmax(dim=1)
    i, j = flat_index // w, flat_index % w
    if not refine:
        return torch.stack([(j + 0.5) * sx, (i + 0.5) * sy], dim=1).to(p_logit.dtype)

    offsets = torch.arange(-1, 2, device=p_logit.device)
    rows = (i[:, None] + offsets[None]).clamp(0, h - 1)  # (B, 3); clipped rows repeat the border
    cols = (j[:, None] + offsets[None]).clamp(0, w - 1)
    valid_r = (i[:, None] + offsets[None] >= 0) & (i[:, None] + offsets[None] < h)
    valid_c = (j[:, None] + offsets[None] >= 0) & (j[:, None] + offsets[None] < w)
    batch = torch.arange(B, device=p_logit.device)[:, None, None]
    patch = p_logit[batch, rows[:, :, None], cols[:, None, :]]  # (B, 3, 3)
    valid = valid_r[:, :, None] & valid_c[:, None, :]
    patch = patch.masked_fill(~valid, float("-inf"))
    weight = torch.softmax(patch.flatten(1), dim=1).view_as(patch)
    u = ((weight.sum(dim=1) * (cols + 0.5)).sum(dim=1)) * sx
    v = ((weight.sum(dim=2) * (rows + 0.5)).sum(dim=1)) * sy
    return torch.stack([u, v], dim=1).to(p_logit.dtype)


def heading(p_n: Tensor, sin: Tensor, cos: Tensor) -> Tensor:
    """(B,) viewing heading psi [rad] in [-pi, pi): atan2(sum P_n S, sum P_n C).

    The paper writes a P_n-weighted average of the per-cell angles atan2(S, C). That breaks at the
    +-180 deg seam: two cells at +179 and -179 deg average to 0 deg, the opposite direction. The
    circular mean averages the unit vectors instead (here the (C, S) vectors, whose length also
    weighs confident cells more) and gives 180 deg.
    """
    s = (p_n * sin).sum(dim=(1, 2))
    c = (p_n * cos).sum(dim=(1, 2))
    return wrap_angle(torch.atan2(s, c))


def led_probabilities(p_n: Tensor, led: Tensor) -> Tensor:
    """(B, n) LED-on probabilities: the LED maps (B, n, h, w) averaged with weights P_n (B, h, w)."""
    return torch.einsum("bhw,bnhw->bn", p_n, led)


# A frame shows the peer when its presence reaches this: some LED read with 3:1 confidence.
PRESENCE_THRESHOLD = 0.5


def presence(led_prob: Tensor) -> Tensor:
    """(B,) "peer in view" score in [0, 1] from the LED probabilities (B, n) read where P points:
    how sure the model is of its surest LED, |2 p - 1|. A Pretext model is trained on every frame,
    and in a frame without the peer no LED can be read, so its LED maps learn to answer 1/2
    there; where the peer is in view the LEDs facing the camera are read with confidence."""
    return (2.0 * led_prob - 1.0).abs().amax(dim=1)


@dataclass(frozen=True)
class ReadoutResult:
    """Per-sample predictions of one batch."""

    uv: Tensor  # (B, 2) image position (u, v) [input px]
    psi: Tensor  # (B,) viewing heading [rad], in [-pi, pi)
    led_prob: Tensor  # (B, n) LED-on probabilities
    p_n: Tensor  # (B, h, w) normalized position belief used for psi and led_prob
    presence: Tensor  # (B,) "peer in view" score in [0, 1] (`presence`)


def flip_average(
    result: ReadoutResult, mirrored: ReadoutResult, width: float, mirror_perm: Tensor
) -> ReadoutResult:
    """Test-time flip: combine the readouts of an image and of its left-right mirror image.

    `mirrored` is the readout of the flipped image, in its own coordinates; it is mapped back
    (u -> width - u, psi -> -psi, LED l read from its mirror partner mirror_perm[l], P_n flipped)
    and averaged with `result`: the mean of the two positions, the circular mean of the two
    headings, the mean of the LED probabilities and of P_n. Why: a trained Pretext model puts P on
    a part of the robot that depends on which way the image faces (seed 1 of Table I sits left of
    the centre seen from the front); its mirror image puts it on the other side, so the mean of
    the two cancels that part of the offset (docs/method.md, "Readouts"). Costs a second forward
    pass and uses no label.
    """
    u = 0.5 * (result.uv[:, 0] + (width - mirrored.uv[:, 0]))
    v = 0.5 * (result.uv[:, 1] + mirrored.uv[:, 1])
    s = torch.sin(result.psi) - torch.sin(mirrored.psi)
    c = torch.cos(result.psi) + torch.cos(mirrored.psi)
    perm = mirror_perm.to(device=result.led_prob.device, dtype=torch.long)
    led_prob = 0.5 * (result.led_prob + mirrored.led_prob[:, perm])
    return ReadoutResult(
        uv=torch.stack([u, v], dim=1),
        psi=wrap_angle(torch.atan2(s, c)),
        led_prob=led_prob,
        p_n=0.5 * (result.p_n + mirrored.p_n.flip(-1)),
        presence=presence(led_prob),
    )


@dataclass(frozen=True)
class Readout:
    """All readouts of a model output with one set of options."""

    stride: Stride  # output stride of the model [input px per cell], int or (sy, sx)
    refine: bool = False  # sub-cell position refinement around the argmax

    def __call__(self, out: ModelOutput) -> ReadoutResult:
        p_n = normalize_p(out[P_LOGIT])
        led_prob = led_probabilities(p_n, out[LED])
        return ReadoutResult(
            uv=position(out[P_LOGIT], self.stride, refine=self.refine),
            psi=heading(p_n, out[SIN], out[COS]),
            led_prob=led_prob,
            p_n=p_n,
            presence=presence(led_prob),
        )
