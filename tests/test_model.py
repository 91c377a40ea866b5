"""The network: output contract, builders' size, stride and receptive field."""

from __future__ import annotations

import pytest
import torch

from ledpretext.errors import ConfigError
from ledpretext.model import (
    COS,
    LED,
    LED_LOGIT,
    MODELS,
    P_LOGIT,
    POOL,
    SIN,
    Conv,
    LedFCN,
    ModelConfig,
    P,
    build_model,
    count_parameters,
    output_shape,
    receptive_field,
)


def test_paper_builder_matches_reference_size() -> None:
    model = MODELS["paper"](4)
    n_params = count_parameters(model)
    rf, stride = receptive_field(model)
    print(f"paper: {n_params} parameters, receptive field {rf} px, stride {stride}")
    assert abs(n_params - 174_000) / 174_000 < 0.10
    assert stride == 8
    assert output_shape(model, 640, 360) == (80, 45)
    assert 160 <= rf <= 190  # reference: about 175 px, a quarter of 640


@pytest.mark.parametrize("name", sorted(MODELS))
def test_receptive_field_is_about_a_quarter_of_the_width(name: str) -> None:
    model = MODELS[name](4)
    W, H = model.input_size
    rf, stride = receptive_field(model)
    rf_height, _ = receptive_field(model, "height")
    print(
        f"{name}: input {W}x{H}, stride {stride}, rf {rf}x{rf_height} px, "
        f"params {count_parameters(model)}"
    )
    assert 0.2 <= rf / W <= 0.35
    assert rf_height <= 0.55 * H  # not taller than about half the image
    assert stride == model.stride


@pytest.mark.parametrize("name", ["cpu_160x90", "cpu_320x180"])
def test_forward_contract(name: str) -> None:
    n = 3
    model = MODELS[name](n).eval()
    W, H = model.input_size
    with torch.no_grad():
        out = model(torch.rand(2, 3, H, W))
    w, h = output_shape(model, W, H)
    for key in (P_LOGIT, P, SIN, COS):
        assert out[key].shape == (2, h, w)
    assert out[LED_LOGIT].shape == out[LED].shape == (2, n, h, w)
    assert torch.allclose(out[P], torch.sigmoid(out[P_LOGIT]))
    assert out[SIN].abs().max() <= 1 and out[COS].abs().max() <= 1
    assert out[LED].min() >= 0 and out[LED].max() <= 1


def test_output_shape_matches_forward_for_odd_sizes() -> None:
    model = MODELS["cpu_160x90"](4).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 77, 131))
    w, h = output_shape(model, 131, 77)
    assert out[P].shape == (1, h, w)


def test_config_builds_and_validates() -> None:
    model = build_model(ModelConfig(builder="cpu_160x90", n_leds=5, head_norm=False, width=0.5))
    assert model.n_leds == 5
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.head_norm.modules())
    with pytest.raises(ConfigError, match="builder"):
        ModelConfig(builder="nope")
    with pytest.raises(ConfigError, match="n_leds"):
        ModelConfig(n_leds=0)


def test_wide_variant_has_more_parameters_same_field() -> None:
    base, wide = MODELS["cpu_160x90"](4), MODELS["cpu_160x90"](4, width=2.0)
    assert receptive_field(base) == receptive_field(wide)
    assert count_parameters(wide) > 3 * count_parameters(base)


# Kernels 1 high in the last layers: a field narrower up and down than across.
FLAT_LAYERS = (Conv(8), POOL, Conv(16), POOL, Conv(16, (1, 3)), Conv(16, (1, 3), 2))


@pytest.mark.parametrize("name", ["cpu_160x90", "flat"])
def test_receptive_field_matches_gradient_support(name: str) -> None:
    """The analytic field equals the input span that reaches a central output cell, across and
    up and down (they differ where the kernels are not square)."""
    if name == "flat":
        model = LedFCN(FLAT_LAYERS, 1, head_norm=False).eval()
    else:
        model = MODELS[name](1, head_norm=False).eval()
    # Positive weights keep every ReLU open and average pools spread the gradient over the whole
    # window (a max-pool routes it to one pixel); neither changes the field's extent.
    for module_name, module in list(model.body.named_modules()):
        if isinstance(module, torch.nn.MaxPool2d):
            parent, _, leaf = module_name.rpartition(".")
            setattr(
                model.body.get_submodule(parent) if parent else model.body,
                leaf,
                torch.nn.AvgPool2d(2, 2),
            )
        if isinstance(module, torch.nn.Conv2d):
            torch.nn.init.constant_(module.weight, 0.01)
    image = torch.rand(1, 3, 128, 128, requires_grad=True)
    out = model(image)
    out[P_LOGIT][0, 16, 16].backward()
    reached = image.grad.abs().sum(dim=(0, 1)) > 0  # (H, W)
    cols = torch.nonzero(reached.any(dim=0)).flatten()
    rows = torch.nonzero(reached.any(dim=1)).flatten()
    assert int(cols.max() - cols.min() + 1) == receptive_field(model)[0]
    assert int(rows.max() - rows.min() + 1) == receptive_field(model, "height")[0]
    assert out[P_LOGIT].shape[1:] == tuple(reversed(output_shape(model, 128, 128)))


def test_output_reads_by_attribute_and_key_and_selects() -> None:
    model = MODELS["cpu_160x90"](4).eval()
    with torch.no_grad():
        out = model(torch.rand(3, 3, 90, 160))
    assert out[P] is out.p and out[LED_LOGIT] is out.led_logit
    sub = out.select(torch.tensor([True, False, True]))
    assert sub.p.shape[0] == 2 and sub.led.shape[0] == 2
    with pytest.raises(KeyError, match="no map"):
        out["q"]


def test_build_model_takes_n_leds_from_the_data() -> None:
    assert build_model(ModelConfig(builder="cpu_160x90"), n_leds=6).n_leds == 6


def test_input_width_resizes_the_input_and_keeps_the_weights_and_the_field() -> None:
    base = build_model(ModelConfig(builder="cpu_128x72"))
    wider = build_model(ModelConfig(builder="cpu_128x72", input_width=160))
    assert base.input_size == (128, 72) and wider.input_size == (160, 90)  # the builder's aspect
    wider.load_state_dict(base.state_dict())  # the same weights: fully convolutional
    assert receptive_field(wider) == receptive_field(base)  # in input px: a smaller share
    wider.eval()
    with torch.no_grad():
        out = wider(torch.rand(1, 3, 90, 160))
    assert out.p.shape == (1, *reversed(output_shape(wider, 160, 90)))
    with pytest.raises(ConfigError, match="16 px") as err:
        ModelConfig(input_width=8)
    assert err.value.field == "input_width"


def test_p_gain_scales_only_the_position_logit() -> None:
    """p_gain = 1 / softmax temperature: same weights, position logit times the gain."""
    torch.manual_seed(0)
    base = build_model(ModelConfig(builder="cpu_128x72", head_norm=False, p_gain=1.0)).eval()
    gained = build_model(ModelConfig(builder="cpu_128x72", head_norm=False, p_gain=4.0)).eval()
    gained.load_state_dict(base.state_dict())  # the gain is config, not a weight
    image = torch.rand(2, 3, 72, 128)
    with torch.no_grad():
        a, b = base(image), gained(image)
    torch.testing.assert_close(b.p_logit, 4.0 * a.p_logit)
    torch.testing.assert_close(b.led_logit, a.led_logit)
    torch.testing.assert_close(b.sin, a.sin)
    with pytest.raises(ConfigError, match="p_gain"):
        ModelConfig(p_gain=0.0)
