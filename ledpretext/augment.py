"""Label-consistent batch augmentations in plain torch (no torchvision), seeded by a Generator.

Geometric augmentations move the labels with the pixels: a horizontal flip mirrors u, negates the
viewing heading psi and swaps mirrored LEDs; a rotation/translation moves (u, v). Photometric ones
leave labels alone. Every function draws its random parameters per sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ledpretext.errors import ConfigError
from ledpretext.readout import wrap_angle
from ledpretext.robots import RobotDescription

# --- Horizontal flip ---


def mirror_permutation(
    azimuths: Sequence[float] | np.ndarray,
    positions: Sequence[Sequence[float]] | np.ndarray,
    *,
    names: Sequence[str] | None = None,
    atol_rad: float = math.radians(3.0),
    atol_m: float = 0.01,
) -> np.ndarray:
    """perm (n,): LED l's mirror image (left <-> right) is LED perm[l].

    A horizontal image flip mirrors the scene about the camera's vertical plane, which turns the
    robot into its left-right mirror: LED l lands where an LED with azimuth -azimuth_l and base
    frame y = -y_l would be. Found from the data (the nearest LED within `atol_rad` and `atol_m`);
    a front or back LED is its own partner. Raises ValueError when an LED has no partner, since
    flipped frames would then carry wrong labels.
    """
    az = np.asarray(azimuths, dtype=np.float64).ravel()
    pos = np.asarray(positions, dtype=np.float64).reshape(len(az), -1)
    labels = list(names) if names is not None else [str(i) for i in range(len(az))]
    perm = np.empty(len(az), dtype=np.int64)
    for l in range(len(az)):  # noqa: E741 (l is the paper's LED index)
        d_az = np.abs((az + az[l] + np.pi) % (2 * np.pi) - np.pi)  # |az_k - (-az_l)| wrapped
        d_y = np.abs(pos[:, 1] + pos[l, 1])
        ok = (d_az <= atol_rad) & (d_y <= atol_m)
        if not ok.any():
            raise ValueError(
                f"LED {labels[l]!r} (azimuth {math.degrees(az[l]):.1f} deg, y {pos[l, 1]:.3f} m) has "
                "no mirror partner (azimuth and y negated); horizontal flips need one"
            )
        cost = np.where(ok, d_az / atol_rad + d_y / atol_m, np.inf)
        perm[l] = int(np.argmin(cost))
    if not np.array_equal(perm[perm], np.arange(len(az))):
        raise ValueError(f"LED mirror pairs are ambiguous (not a pairing): {perm.tolist()}")
    return perm


def mirror_permutation_for(robot: RobotDescription) -> np.ndarray:
    """`mirror_permutation` of a robot description's LEDs."""
    return mirror_permutation(
        robot.led_azimuths, [led.position for led in robot.leds], names=robot.led_names
    )


def permute_leds(x: Tensor, perm: Tensor | np.ndarray, mask: Tensor | None = None) -> Tensor:
    """x (B, n, ...) with the LED axis permuted (x'[:, l] = x[:, perm[l]]) where `mask` (B,)."""
    perm_t = (perm if isinstance(perm, Tensor) else torch.as_tensor(np.asarray(perm))).to(
        device=x.device, dtype=torch.long
    )
    permuted = x[:, perm_t]
    if mask is None:
        return permuted
    return torch.where(mask.reshape(-1, *([1] * (x.dim() - 1))), permuted, x)


def hflip(
    images: Tensor,
    u: Tensor,
    psi: Tensor,
    leds: Tensor,
    mirror_perm: Tensor | np.ndarray,
    *,
    mask: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mirror images left-right: u -> W - u, psi -> -psi, LED labels (B, n) permuted by mirror_perm.

    With pixel centres at j + 0.5, column j moves to W - 1 - j, whose centre is W - (j + 0.5), so
    continuous coordinates map exactly to W - u. `mask` (B,) bool flips only those samples.
    Unknown-label masks (B, n) must be permuted the same way (`permute_leds`).
    """
    W = images.shape[-1]
    sel = torch.ones(len(images), dtype=torch.bool, device=images.device) if mask is None else mask
    images = torch.where(sel[:, None, None, None], images.flip(-1), images)
    u = torch.where(sel, W - u, u)
    psi = torch.where(sel, wrap_angle(-psi), psi)
    return images, u, psi, permute_leds(leds, mirror_perm, sel)


# --- Random parameters ---


def _uniform(
    n: int, lo: float, hi: float, generator: torch.Generator | None, like: Tensor
) -> Tensor:
    """n draws from U[lo, hi) on the generator's device, moved to `like`'s device and dtype."""
    device = generator.device if generator is not None else torch.device("cpu")
    r = torch.rand(n, generator=generator, device=device)
    return (lo + (hi - lo) * r).to(like)


def _bernoulli(n: int, p: float, generator: torch.Generator | None, like: Tensor) -> Tensor:
    return _uniform(n, 0.0, 1.0, generator, like) < p


# --- Photometric ---

# RGB -> YIQ (NTSC). Hue rotation is a rotation of the (I, Q) chroma plane: a cheap linear stand-in
# for an HSV hue shift (it keeps luma Y exactly; HSV would keep the max channel instead).
_RGB_TO_YIQ = torch.tensor(
    [[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263], [0.211456, -0.522591, 0.311135]]
)
_LUMA = _RGB_TO_YIQ[0]


def _luma(images: Tensor) -> Tensor:
    return torch.einsum("c,bchw->bhw", _LUMA.to(images), images)[:, None]


def hue_rotation_matrices(angle: Tensor) -> Tensor:
    """(B, 3, 3) RGB -> RGB matrices rotating hue by `angle` (B,) [rad] in the YIQ chroma plane."""
    to_yiq = _RGB_TO_YIQ.to(angle)
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.zeros(len(angle), 3, 3).to(angle)
    rot[:, 0, 0] = 1.0
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = c, -s, s, c
    return torch.linalg.inv(to_yiq) @ rot @ to_yiq


def color_jitter(
    images: Tensor,
    brightness: float = 0.4,
    contrast: float = 0.0,
    saturation: float = 0.0,
    hue: float = 0.2,
    *,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Per-sample colour jitter with torchvision's parameter meaning (clamped to [0, 1] per step).

    brightness, contrast, saturation: factor drawn from U[1 - x, 1 + x] (0 = off); contrast blends
    with the image's mean luma, saturation with each pixel's luma. hue in [0, 0.5]: shift drawn
    from U[-hue, hue] turns of the colour wheel, applied as a YIQ rotation. The defaults are the
    reference's (brightness 0.4, hue 0.2).
    """
    if not 0.0 <= hue <= 0.5:
        raise ValueError(f"hue must be in [0, 0.5] (a fraction of a turn), got {hue}")
    B = len(images)
    x = images
    if brightness > 0:
        f = _uniform(B, max(0.0, 1 - brightness), 1 + brightness, generator, x)
        x = (x * f[:, None, None, None]).clamp(0, 1)
    if contrast > 0:
        f = _uniform(B, max(0.0, 1 - contrast), 1 + contrast, generator, x)[:, None, None, None]
        mean = _luma(x).mean(dim=(2, 3), keepdim=True)
        x = (mean + f * (x - mean)).clamp(0, 1)
    if saturation > 0:
        f = _uniform(B, max(0.0, 1 - saturation), 1 + saturation, generator, x)[:, None, None, None]
        gray = _luma(x)
        x = (gray + f * (x - gray)).clamp(0, 1)
    if hue > 0:
        angle = _uniform(B, -hue, hue, generator, x) * 2 * math.pi
        x = torch.einsum("bij,bjhw->bihw", hue_rotation_matrices(angle), x).clamp(0, 1)
    return x


def low_frequency_noise(
    images: Tensor,
    amplitude: float,
    *,
    cells: tuple[int, int] = (9, 16),
    generator: torch.Generator | None = None,
) -> Tensor:
    """Add smooth grey noise: Gaussian on a coarse (rows, cols) grid, bilinearly upsampled.

    A cheap stand-in for the reference's simplex noise (uneven lighting and blotches). Each
    sample's strength is drawn from U[0, amplitude].
    """
    B, _, H, W = images.shape
    device = generator.device if generator is not None else torch.device("cpu")
    coarse = torch.randn(B, 1, *cells, generator=generator, device=device).to(images)
    noise = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)
    strength = _uniform(B, 0.0, amplitude, generator, images)[:, None, None, None]
    return (images + strength * noise).clamp(0, 1)


# --- Rotation and translation ---


def affine_matrices(angle: Tensor, tx: Tensor, ty: Tensor, W: int, H: int) -> Tensor:
    """(B, 2, 3) forward maps in pixels: p_out = R(angle) (p_in - c) + c + t, c the image centre.

    R is the usual rotation matrix in (u right, v down) coordinates, so a positive angle turns the
    picture clockwise on screen.
    """
    c, s = torch.cos(angle), torch.sin(angle)
    cx, cy = W / 2.0, H / 2.0
    A = torch.zeros(len(angle), 2, 3).to(angle)
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = c, -s, s, c
    A[:, 0, 2] = cx + tx - (c * cx - s * cy)
    A[:, 1, 2] = cy + ty - (s * cx + c * cy)
    return A


def _sampling_theta(forward: Tensor, W: int, H: int) -> Tensor:
    """affine_grid's theta (output -> input, normalized, align_corners=False) for pixel maps.

    With align_corners=False the normalized coordinate is n = 2 p / size - 1 for a continuous pixel
    coordinate p (centres at j + 0.5), i.e. p = S n + c with S = diag(W/2, H/2), c = (W/2, H/2).
    """
    M = forward[:, :, :2]
    t = forward[:, :, 2]
    M_inv = torch.linalg.inv(M)
    S = torch.diag(torch.tensor([W / 2.0, H / 2.0])).to(forward)
    S_inv = torch.linalg.inv(S)
    c = torch.tensor([W / 2.0, H / 2.0]).to(forward)
    # p_in = M^-1 (p_out - t) with p = S n + c  =>  n_in = S^-1 M^-1 S n_out + S^-1 (M^-1 (c - t) - c)
    lin = S_inv @ M_inv @ S
    off = torch.einsum("ij,bj->bi", S_inv, torch.einsum("bij,bj->bi", M_inv, c - t) - c)
    return torch.cat([lin, off[:, :, None]], dim=2)


def warp_affine(images: Tensor, forward: Tensor) -> Tensor:
    """Warp images by per-sample pixel-space forward maps (B, 2, 3); uncovered pixels are black.

    Black (zeros) rather than reflection padding: a reflected border could show a second robot.
    """
    B, C, H, W = images.shape
    theta = _sampling_theta(forward, W, H)
    grid = F.affine_grid(theta, [B, C, H, W], align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def random_affine(
    images: Tensor,
    u: Tensor,
    v: Tensor,
    max_rot_deg: float = 9.0,
    max_translate: float = 0.1,
    *,
    generator: torch.Generator | None = None,
    mask: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Random rotation about the image centre and translation; (u, v) move with the pixels.

    Angle from U[-max_rot_deg, max_rot_deg], shifts from U[-max_translate, max_translate] times the
    image width / height (torchvision's meaning). psi is unchanged: a camera roll does not change
    from which side the robot is seen. Samples outside `mask` (B,) keep identity parameters.
    The robot may leave the image: check (u, v) against the image before using it as a label.
    """
    B, _, H, W = images.shape
    angle = _uniform(B, -max_rot_deg, max_rot_deg, generator, images) * (math.pi / 180)
    tx = _uniform(B, -max_translate, max_translate, generator, images) * W
    ty = _uniform(B, -max_translate, max_translate, generator, images) * H
    if mask is not None:
        keep = mask.to(images.device)
        angle, tx, ty = (torch.where(keep, x, torch.zeros_like(x)) for x in (angle, tx, ty))
    A = affine_matrices(angle, tx, ty, W, H)
    u_new = A[:, 0, 0] * u + A[:, 0, 1] * v + A[:, 0, 2]
    v_new = A[:, 1, 0] * u + A[:, 1, 1] * v + A[:, 1, 2]
    return warp_affine(images, A), u_new.to(u), v_new.to(v)


# --- Composition ---


@dataclass
class AugmentConfig:
    """Training augmentations; probabilities are per sample. The defaults are the `cpu` recipe's:
    flips and mild brightness. Hue jitter recolours the LEDs and the bumper, the very cues the
    pretext reads, and rotations/translations slowed the start of learning (docs/method.md); the
    reference code's values are given for each."""

    hflip_p: float = 0.5  # chance of a horizontal flip (mirrors u, negates psi, swaps LEDs)
    affine_p: float = 0.0  # chance of a random rotation + translation (the reference: 1)
    max_rot_deg: float = 9.0  # rotation drawn from U[-x, x] [deg]
    max_translate: float = 0.1  # shift drawn from U[-x, x] times the image width / height
    color_p: float = 1.0  # chance of colour jitter (magnitude is random too)
    brightness: float = 0.2  # brightness factor from U[1 - x, 1 + x] (the reference: 0.4)
    contrast: float = 0.0  # contrast factor from U[1 - x, 1 + x]; 0 = off (the reference: off)
    saturation: float = 0.0  # saturation factor from U[1 - x, 1 + x]; 0 = off (the reference: off)
    hue: float = 0.0  # hue shift from U[-x, x] turns, x in [0, 0.5] (the reference: 0.2)
    noise_p: float = 0.0  # chance of smooth grey noise (stand-in for the reference's simplex noise)
    noise_amplitude: float = 0.1  # noise strength drawn from U[0, x] (image values are in [0, 1])

    def __post_init__(self) -> None:
        for name in ("hflip_p", "affine_p", "color_p", "noise_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(
                    f"must be a probability in [0, 1], got {getattr(self, name)}", field=name
                )
        if not 0.0 <= self.hue <= 0.5:
            raise ConfigError(
                f"must be in [0, 0.5] (a fraction of a turn), got {self.hue}", field="hue"
            )
        for name in (
            "max_rot_deg",
            "max_translate",
            "brightness",
            "contrast",
            "saturation",
            "noise_amplitude",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"must be non-negative, got {getattr(self, name)}", field=name)


Augment = AugmentConfig  # the name in the design brief


class AugBatch(NamedTuple):
    """The tensors an augmentation reads and rewrites. u, v, psi may be NaN where unknown."""

    images: Tensor  # (B, 3, H, W) RGB in [0, 1]
    u: Tensor  # (B,) [px]
    v: Tensor  # (B,) [px]
    psi: Tensor  # (B,) [rad]
    leds: Tensor  # (B, n) LED labels
    led_mask: Tensor  # (B, n) bool, known labels
    visible: Tensor  # (B,) bool, robot inside the image


def apply(
    cfg: AugmentConfig,
    batch: AugBatch,
    mirror_perm: Tensor | np.ndarray | None,
    generator: torch.Generator | None = None,
) -> AugBatch:
    """Flip, then rotate/translate, then colour jitter and noise, each with its probability.

    `mirror_perm` (from `mirror_permutation`) may be None only when flips are off. `visible` is
    cleared where the affine moved the robot out of the image.
    """
    images, u, v, psi, leds, led_mask, visible = batch
    B, _, H, W = images.shape
    if cfg.hflip_p > 0:
        if mirror_perm is None:
            raise ValueError("hflip_p > 0 needs the LED mirror permutation (mirror_permutation)")
        flip = _bernoulli(B, cfg.hflip_p, generator, images)
        images, u, psi, leds = hflip(images, u, psi, leds, mirror_perm, mask=flip)
        led_mask = permute_leds(led_mask, mirror_perm, flip)
    if cfg.affine_p > 0 and (cfg.max_rot_deg > 0 or cfg.max_translate > 0):
        move = _bernoulli(B, cfg.affine_p, generator, images)
        images, u, v = random_affine(
            images, u, v, cfg.max_rot_deg, cfg.max_translate, generator=generator, mask=move
        )
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)  # False for NaN
        visible = visible & inside
    if cfg.color_p > 0:
        jitter = _bernoulli(B, cfg.color_p, generator, images)
        jittered = color_jitter(
            images, cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue, generator=generator
        )
        images = torch.where(jitter[:, None, None, None], jittered, images)
    if cfg.noise_p > 0 and cfg.noise_amplitude > 0:
        noisy_sel = _bernoulli(B, cfg.noise_p, generator, images)
        noisy = low_frequency_noise(images, cfg.noise_amplitude, generator=generator)
        images = torch.where(noisy_sel[:, None, None, None], noisy, images)
    return AugBatch(images, u, v, psi, leds, led_mask, visible)


# Keys of the training loop's batch dict, in `AugBatch` order.
BATCH_KEYS: tuple[str, ...] = ("image", "u", "v", "psi", "leds", "led_mask", "visible")


def apply_augment(
    batch: dict[str, Tensor],
    cfg: AugmentConfig,
    mirror_perm: Tensor | np.ndarray | None,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """`apply` on a batch dict with `BATCH_KEYS`; other keys pass through unchanged. A batch
    without pose labels (a Pretext run's: no u, v, psi, visible) is augmented the same way."""
    images = batch["image"]
    unknown = torch.full((len(images),), float("nan"), device=images.device)
    defaults = {"u": unknown, "v": unknown, "psi": unknown,
                "visible": torch.zeros(len(images), dtype=torch.bool, device=images.device)}  # fmt: skip
    given = AugBatch(*(batch[k] if k in batch else defaults[k] for k in BATCH_KEYS))
    out = apply(cfg, given, mirror_perm, generator)
    return batch | {k: v for k, v in zip(BATCH_KEYS, out, strict=True) if k in batch}
