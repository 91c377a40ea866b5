"""The fully convolutional network: image -> position, heading and LED-state maps.

The network is a plain module that returns maps only; readouts (`readout.py`) and losses
(`losses.py`) are pure functions of its output. Named builders live in the `MODELS` dict.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final, Literal

import torch
from torch import Tensor, nn

from ledpretext.errors import ConfigError

# Keys of `ModelOutput`, as constants so callers do not spell strings.
P_LOGIT: Final = "p_logit"
P: Final = "p"
SIN: Final = "sin"
COS: Final = "cos"
LED_LOGIT: Final = "led_logit"
LED: Final = "led"


@dataclass
class ModelOutput:
    """Maps predicted for a batch; h, w are the output grid, n the number of LEDs.

    Read fields as attributes (`out.p`) or by key (`out[P]`), whichever reads better.
    """

    p_logit: Tensor  # (B, h, w) robot-presence logit
    p: Tensor  # (B, h, w) sigmoid(p_logit), in [0, 1]
    sin: Tensor  # (B, h, w) sine of the viewing heading psi, tanh, in [-1, 1]
    cos: Tensor  # (B, h, w) cosine of the viewing heading psi, tanh, in [-1, 1]
    led_logit: Tensor  # (B, n, h, w) LED-on logits
    led: Tensor  # (B, n, h, w) sigmoid(led_logit), in [0, 1]

    def __getitem__(self, key: str) -> Tensor:
        if key not in OUTPUT_KEYS:
            raise KeyError(f"ModelOutput has no map {key!r}; keys: {OUTPUT_KEYS}")
        return getattr(self, key)

    def select(self, index: Tensor | slice) -> ModelOutput:
        """The maps of a subset of the batch (boolean mask, indices or slice)."""
        return ModelOutput(**{k: getattr(self, k)[index] for k in OUTPUT_KEYS})


OUTPUT_KEYS: Final = (P_LOGIT, P, SIN, COS, LED_LOGIT, LED)


# Head channel layout: [p, sin, cos, led_0 .. led_{n-1}].
N_POSE_CHANNELS: Final = 3


@dataclass(frozen=True)
class Conv:
    """One Conv-BN-ReLU block of the body, with 'same' padding."""

    channels: int  # output channels before the width multiplier
    kernel: int | tuple[int, int] = 3  # square kernel size, or (height, width)
    dilation: int = 1


POOL: Final = "pool"  # a 2x2 max-pool with stride 2
LayerSpec = Conv | Literal["pool"]


class ConvBlock(nn.Sequential):
    """Conv (no bias: BN follows) -> BatchNorm -> ReLU."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel: int | tuple[int, int], dilation: int
    ) -> None:
        kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
        padding = (dilation * (kh - 1) // 2, dilation * (kw - 1) // 2)
        kernel = (kh, kw)
        super().__init__(
            nn.Conv2d(
                in_channels, out_channels, kernel, padding=padding, dilation=dilation, bias=False
            ),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class LedFCN(nn.Module):
    """Body of Conv-BN-ReLU blocks and max-pools, then a 1x1 head to 3 + n_leds maps.

    `head_norm` adds a BatchNorm on the head's outputs, as the reference model does; it keeps the
    logits of all maps at a comparable scale early in training.

    `p_gain` multiplies the position logit. The spatial softmax that normalizes P in the pretext
    loss then runs at temperature 1 / p_gain: with a gain of 4 the position belief concentrates
    about four times faster per optimizer step, which decides whether the pretext loss leaves its
    chance plateau within a CPU budget (docs/notebook/2026-12-method-measurements.md, "Temperature
    of P"). The argmax readout is unchanged by it.
    """

    def __init__(
        self,
        layers: Sequence[LayerSpec],
        n_leds: int,
        *,
        head_norm: bool = True,
        width: float = 1.0,
        p_gain: float = 1.0,
        in_channels: int = 3,
        input_size: tuple[int, int] = (640, 360),
    ) -> None:
        super().__init__()
        if n_leds < 1:
            raise ConfigError(f"need at least one LED, got {n_leds}", field="n_leds")
        if width <= 0:
            raise ConfigError(f"must be positive, got {width}", field="width")
        if not p_gain > 0:
            raise ConfigError(f"must be positive, got {p_gain}", field="p_gain")
        self.n_leds = n_leds
        self.p_gain = float(p_gain)
        # (W, H) the frames are resized to: the builder's, or ModelConfig.input_width's.
        self.input_size = input_size
        blocks: list[nn.Module] = []
        channels = in_channels
        for spec in layers:
            if spec == POOL:
                blocks.append(nn.MaxPool2d(2, 2))
            else:
                assert isinstance(spec, Conv)
                out = max(1, round(spec.channels * width))
                blocks.append(ConvBlock(channels, out, spec.kernel, spec.dilation))
                channels = out
        self.body = nn.Sequential(*blocks)
        self.head = nn.Conv2d(channels, N_POSE_CHANNELS + n_leds, 1)
        self.head_norm = nn.BatchNorm2d(N_POSE_CHANNELS + n_leds) if head_norm else nn.Identity()
        self.stride = receptive_field(self)[1]  # output stride [input px per cell]

    def forward(self, image: Tensor) -> ModelOutput:
        """image (B, 3, H, W) float RGB in [0, 1] -> maps on the (H/stride, W/stride) grid."""
        maps = self.head_norm(self.head(self.body(image)))
        p_logit = maps[:, 0] * self.p_gain
        led_logit = maps[:, N_POSE_CHANNELS:]
        return ModelOutput(
            p_logit=p_logit,
            p=torch.sigmoid(p_logit),
            sin=torch.tanh(maps[:, 1]),
            cos=torch.tanh(maps[:, 2]),
            led_logit=led_logit,
            led=torch.sigmoid(led_logit),
        )


Axis = Literal["width", "height"]  # across the image, or up and down


def _geometry_layers(model: nn.Module, axis: Axis = "width") -> list[tuple[int, int, int, int]]:
    """(kernel, dilation, stride, padding) of every layer that changes the spatial geometry, along
    one image axis (PyTorch's pairs are (height, width)).

    Walks the modules in registration order, which is the forward order for `LedFCN`.
    """
    index = 0 if axis == "height" else -1
    out = []
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.MaxPool2d | nn.AvgPool2d):
            k, d, s, p = (
                _along(getattr(module, name, 1), index)
                for name in ("kernel_size", "dilation", "stride", "padding")
            )
            out.append((k, d, s, p))
    return out


def _along(value: int | tuple[int, ...], index: int) -> int:
    return value[index] if isinstance(value, tuple) else int(value)


def receptive_field(model: nn.Module, axis: Axis = "width") -> tuple[int, int]:
    """(rf_px, stride_px): the receptive field of one output cell and the output stride [px],
    across the image (`axis="width"`) or up and down (`"height"`; they differ for layers whose
    kernels are not square).

    Analytic, from the layers: each layer with effective kernel k_eff = d (k - 1) + 1 widens the
    field by (k_eff - 1) times the current jump, and multiplies the jump by its stride.
    """
    rf, jump = 1, 1
    for k, d, s, _ in _geometry_layers(model, axis):
        rf += (d * (k - 1)) * jump
        jump *= s
    return rf, jump


def output_shape(model: nn.Module, W: int, H: int) -> tuple[int, int]:
    """(w, h) of the output maps for a W x H input (the same order as the arguments).

    Uses PyTorch's floor rule per layer, so sizes that are not multiples of the stride lose the
    last partial cell (e.g. 90 px high at stride 4 gives 22 rows covering 88 px).
    """
    w, h = W, H
    for k, d, s, p in _geometry_layers(model, "width"):
        w = (w + 2 * p - d * (k - 1) - 1) // s + 1
    for k, d, s, p in _geometry_layers(model, "height"):
        h = (h + 2 * p - d * (k - 1) - 1) // s + 1
    return w, h


# --- Named builders. Each is (n_leds, **kw) -> LedFCN; kw go to LedFCN (head_norm, width). ---

# The reference "model_s_wide": 640x360 in, stride 8 (80x45 maps), ~174k parameters, field 184 px
# (0.29 of the width). The early kernels are not given in the reference notes; 3x3 everywhere hits
# both the parameter count and the ~175 px field.
PAPER_LAYERS: Final[tuple[LayerSpec, ...]] = (
    Conv(12), Conv(24), POOL, Conv(32), POOL, Conv(32), POOL, Conv(64, 5, 3), Conv(64, 5, 2),
)  # fmt: skip
# 160x90 in, stride 4 (40x22 maps), field 44 px: the paper's quarter-width locality at 1/4 scale.
CPU_160X90_LAYERS: Final[tuple[LayerSpec, ...]] = (
    Conv(12), Conv(24), POOL, Conv(32), POOL, Conv(32), Conv(64, 3, 2), Conv(64, 3),
)  # fmt: skip
# 320x180 in, stride 8 (40x22 maps), field 88 px.
CPU_320X180_LAYERS: Final[tuple[LayerSpec, ...]] = (
    Conv(12), Conv(24), POOL, Conv(32), POOL, Conv(32), POOL, Conv(64, 3, 2), Conv(64, 3, 2),
)  # fmt: skip
# 128x72 in, stride 4 (32x18 maps), field 36 px: slim channels so one CPU core trains an epoch of
# 10k frames in about two minutes (the 160x90 model above takes about five times as long).
CPU_128X72_LAYERS: Final[tuple[LayerSpec, ...]] = (
    Conv(8), Conv(16), POOL, Conv(24), POOL, Conv(32), Conv(48), Conv(48),
)  # fmt: skip


def build_paper(n_leds: int, **kw) -> LedFCN:
    return LedFCN(PAPER_LAYERS, n_leds, input_size=(640, 360), **kw)


def build_cpu_160x90(n_leds: int, **kw) -> LedFCN:
    return LedFCN(CPU_160X90_LAYERS, n_leds, input_size=(160, 90), **kw)


def build_cpu_128x72(n_leds: int, **kw) -> LedFCN:
    return LedFCN(CPU_128X72_LAYERS, n_leds, input_size=(128, 72), **kw)


def build_cpu_320x180(n_leds: int, **kw) -> LedFCN:
    return LedFCN(CPU_320X180_LAYERS, n_leds, input_size=(320, 180), **kw)


MODELS: dict[str, Callable[..., LedFCN]] = {
    "paper": build_paper,
    "cpu_128x72": build_cpu_128x72,
    "cpu_160x90": build_cpu_160x90,
    "cpu_320x180": build_cpu_320x180,
}


@dataclass
class ModelConfig:
    """Which network to build; recorded in checkpoints. The defaults are the `cpu` recipe's."""

    builder: str = "cpu_128x72"  # key of MODELS
    n_leds: int = 4  # LED maps to predict; build_model(n_leds=...) from the data overrides it
    # BatchNorm on the head's output maps, as the reference model has: off, since it pins the mean
    # and spread of P's logits over the batch and the Upperbound's P then learned far slower.
    head_norm: bool = False
    width: float | None = None  # channel multiplier for the body; None = the builder's default
    # Gain on the position logit = 1 / softmax temperature of P_n: at 4 the belief concentrates
    # four times faster per step, at 1 (the paper) it did not leave chance within the CPU budget.
    p_gain: float = 4.0
    # Input width [px] the frames are resized to; the height keeps the builder's aspect. None =
    # the builder's own size. The network is fully convolutional, so the same weights run at any
    # size and a checkpoint can be fine-tuned at another (`init_from`): the receptive field stays
    # the same in input pixels, so a wider input makes it a smaller share of the image.
    input_width: int | None = None

    def __post_init__(self) -> None:
        if self.builder not in MODELS:
            raise ConfigError(
                f"unknown builder {self.builder!r}, expected one of {sorted(MODELS)}",
                field="builder",
            )
        if self.n_leds < 1:
            raise ConfigError(f"need at least one LED, got {self.n_leds}", field="n_leds")
        if self.width is not None and self.width <= 0:
            raise ConfigError(f"must be positive, got {self.width}", field="width")
        if not self.p_gain > 0:
            raise ConfigError(f"must be positive, got {self.p_gain}", field="p_gain")
        if self.input_width is not None and self.input_width < 16:
            raise ConfigError(
                f"must be at least 16 px, got {self.input_width}", field="input_width"
            )


def build_model(config: ModelConfig, n_leds: int | None = None) -> LedFCN:
    """The network a `ModelConfig` describes; `n_leds` (from the data) overrides config.n_leds."""
    kw: dict = {"head_norm": config.head_norm, "p_gain": config.p_gain}
    if config.width is not None:
        kw["width"] = config.width
    model = MODELS[config.builder](config.n_leds if n_leds is None else n_leds, **kw)
    if config.input_width is not None:
        w, h = model.input_size
        model.input_size = (config.input_width, round(config.input_width * h / w))
    return model


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "COS",
    "LED",
    "LED_LOGIT",
    "MODELS",
    "P",
    "P_LOGIT",
    "POOL",
    "SIN",
    "Conv",
    "LedFCN",
    "ModelConfig",
    "ModelOutput",
    "OUTPUT_KEYS",
    "build_model",
    "count_parameters",
    "output_shape",
    "receptive_field",
]
