"""Losses on hand-made maps: LED weights, pretext loss, position target, upperbound loss."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from ledpretext.losses import (
    Clamp,
    flip_consistency,
    led_weights,
    position_target,
    pretext_loss,
    smooth_p,
    upperbound_loss,
)
from ledpretext.model import MODELS, ModelOutput

AZ = torch.tensor([0.0, math.pi, math.pi / 2, -math.pi / 2])  # bf, bb, tl, tr


def maps(
    B: int = 2, n: int = 4, h: int = 5, w: int = 6, *, requires_grad: bool = False, seed: int = 0
) -> tuple[ModelOutput, dict[str, torch.Tensor]]:
    """A ModelOutput built from raw leaf tensors (returned too, to check their gradients)."""
    g = torch.Generator().manual_seed(seed)
    leaves = {
        "p_logit": torch.randn(B, h, w, generator=g),
        "sin_raw": torch.randn(B, h, w, generator=g),
        "cos_raw": torch.randn(B, h, w, generator=g),
        "led_logit": torch.randn(B, n, h, w, generator=g),
    }
    for t in leaves.values():
        t.requires_grad_(requires_grad)
    out = ModelOutput(
        p_logit=leaves["p_logit"],
        p=torch.sigmoid(leaves["p_logit"]),
        sin=torch.tanh(leaves["sin_raw"]),
        cos=torch.tanh(leaves["cos_raw"]),
        led_logit=leaves["led_logit"],
        led=torch.sigmoid(leaves["led_logit"]),
    )
    return out, leaves


def heading_maps(
    psi: float, scale: float = 0.8, shape=(1, 1, 1)
) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full(shape, math.sin(psi) * scale), torch.full(shape, math.cos(psi) * scale)


def test_led_weights_relu_at_psi_zero() -> None:
    sin, cos = heading_maps(0.0)
    W = led_weights(sin, cos, AZ, "relu")[0, :, 0, 0]
    assert torch.allclose(W, torch.tensor([1.0, 0.0, 0.0, 0.0]), atol=1e-5)


def test_led_weights_shifted_at_psi_zero() -> None:
    sin, cos = heading_maps(0.0)
    W = led_weights(sin, cos, AZ, "shifted")[0, :, 0, 0]
    # (1 + cos) / 2 = [1, 0, 0.5, 0.5], normalized by their sum 2.
    assert torch.allclose(W, torch.tensor([0.5, 0.0, 0.25, 0.25]), atol=1e-5)


def test_led_weights_between_two_leds() -> None:
    sin, cos = heading_maps(math.pi / 4)  # camera front-left: bf and tl at cos 45 deg each
    W = led_weights(sin, cos, AZ, "relu")[0, :, 0, 0]
    assert torch.allclose(W, torch.tensor([0.5, 0.0, 0.5, 0.0]), atol=1e-5)


@pytest.mark.parametrize("clamp", ["relu", "shifted"])
def test_led_weights_sum_to_one_even_when_degenerate(clamp: str) -> None:
    sin = torch.tensor([[[0.0, 0.3]]])
    cos = torch.tensor([[[0.0, -0.9]]])  # first cell: S = C = 0
    # A layout with a gap over 180 deg: at psi = -135 deg both relu weights would be zero.
    for az in (AZ, torch.tensor([0.0, math.pi / 2])):
        W = led_weights(sin, cos, az, clamp)  # type: ignore[arg-type]
        assert torch.allclose(W.sum(dim=1), torch.ones(1, 1, 2), atol=1e-6)
        assert torch.isfinite(W).all()


def _best_heading(clamp: Clamp, led_logit: torch.Tensor, labels: torch.Tensor) -> float:
    """The heading [deg] that minimizes the pretext loss of one cell with these LED logits."""
    psis = torch.deg2rad(torch.arange(-180.0, 180.0, 0.5))
    k = psis.numel()
    out = ModelOutput(
        p_logit=torch.zeros(k, 1, 1),  # one cell: P_n = 1 there
        p=torch.full((k, 1, 1), 0.5),
        sin=torch.sin(psis)[:, None, None] * 0.8,
        cos=torch.cos(psis)[:, None, None] * 0.8,
        led_logit=led_logit.reshape(1, -1, 1, 1).expand(k, -1, 1, 1),
        led=torch.sigmoid(led_logit).reshape(1, -1, 1, 1).expand(k, -1, 1, 1),
    )
    losses = [
        pretext_loss(
            out.select(slice(i, i + 1)), labels, torch.ones_like(labels).bool(), AZ, clamp=clamp
        )[0]
        for i in range(k)
    ]
    return math.degrees(psis[int(torch.stack(losses).argmin())].item())


def test_relu_clamp_turns_heading_to_the_best_read_led_shifted_to_their_mean() -> None:
    # Camera front-left: bf (0 deg) and tl (90 deg) face it, bb and tr cannot be read (logit 0).
    # bf is lit and read confidently, tl is dark and read less so: BCE 0.05 against 0.3.
    labels = torch.tensor([[1.0, 0.0, 0.0, 1.0]])  # bf, bb, tl, tr
    led_logit = torch.tensor(
        [math.log(1 / math.expm1(0.05)), 0.0, -math.log(1 / math.expm1(0.3)), 0.0]
    )
    bce = F.binary_cross_entropy_with_logits(led_logit, labels[0], reduction="none")
    assert torch.allclose(bce, torch.tensor([0.05, math.log(2), 0.3, math.log(2)]), atol=1e-5)
    # relu: between two LEDs the loss is monotone in the heading (its derivative is
    # (BCE_tl - BCE_bf) / (cos + sin)^2), so it is lowest on the better-read LED: 0 deg, not 45.
    assert _best_heading("relu", led_logit, labels) == pytest.approx(0.0, abs=0.5)
    # shifted: the loss is linear in (cos, sin), lowest at the mean of the LED directions
    # weighted by how much better than chance each is read (ln 2 - BCE): 31.4 deg here.
    gain = math.log(2) - bce
    expected = math.degrees(math.atan2(gain[2] - gain[3], gain[0] - gain[1]))
    assert expected == pytest.approx(31.4, abs=0.1)
    assert _best_heading("shifted", led_logit, labels) == pytest.approx(expected, abs=0.5)


def test_pretext_loss_with_p_on_one_cell() -> None:
    out, _ = maps(B=1)
    i, j = 2, 3
    p_logit = torch.full_like(out["p_logit"], -50.0)
    p_logit[0, i, j] = 50.0  # softmax puts all mass on (i, j)
    out = dataclasses.replace(out, p_logit=p_logit, p=torch.sigmoid(p_logit))
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    total, parts = pretext_loss(out, labels, mask, AZ)

    bce = F.binary_cross_entropy_with_logits(
        out["led_logit"][0, :, i, j], labels[0], reduction="none"
    )
    W = led_weights(out["sin"], out["cos"], AZ, "relu")[0, :, i, j]
    expected = (bce * W).sum() / 4
    assert total.item() == pytest.approx(expected.item(), rel=1e-5)
    per_led = torch.stack([parts[f"pretext/{k}"] for k in range(4)])
    assert torch.allclose(per_led, bce * W / 4, atol=1e-6)
    assert parts["pretext"].item() == pytest.approx(per_led.sum().item(), rel=1e-5)
    assert parts["p_n_max"].item() == pytest.approx(1.0, abs=1e-6)


def test_smoothed_p_on_one_cell_pays_the_mean_loss_of_its_neighbourhood() -> None:
    out, _ = maps(B=1)
    i, j = 2, 3
    p_logit = torch.full_like(out["p_logit"], -50.0)
    p_logit[0, i, j] = 50.0
    out = dataclasses.replace(out, p_logit=p_logit, p=torch.sigmoid(p_logit))
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    total, parts = pretext_loss(out, labels, mask, AZ, p_blur=3)

    bce = F.binary_cross_entropy_with_logits(
        out["led_logit"][0], labels[0, :, None, None].expand(4, 5, 6), reduction="none"
    )
    W = led_weights(out["sin"], out["cos"], AZ, "relu")[0]
    cell = (bce * W).sum(dim=0) / 4  # (h, w): the paper's loss of each cell
    expected = cell[i - 1 : i + 2, j - 1 : j + 2].mean()
    assert total.item() == pytest.approx(expected.item(), rel=1e-5)
    # The diagnostics describe P_n itself, not its smoothed weights.
    assert parts["p_n_max"].item() == pytest.approx(1.0, abs=1e-6)


def test_smooth_p_keeps_mass_at_the_border_and_refuses_even_sizes() -> None:
    p = torch.zeros(1, 5, 6)
    p[0, 0, 0] = 1.0
    s = smooth_p(p, 3)
    assert s.sum().item() == pytest.approx(1.0)
    assert torch.allclose(s[0, :2, :2], torch.full((2, 2), 0.25))  # the box cut at the corner
    assert smooth_p(p, 1) is p
    for bad in (0, 2, -1):
        with pytest.raises(ValueError, match="odd"):
            smooth_p(p, bad)


def test_pretext_loss_sum_normalization_and_names() -> None:
    out, _ = maps(B=2)
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    mask = torch.ones(2, 4, dtype=torch.bool)
    total, parts = pretext_loss(
        out, labels, mask, AZ, p_norm="sum", clamp="shifted", led_names=["bf", "bb", "tl", "tr"]
    )
    assert set(parts) >= {"pretext", "pretext/bf", "pretext/tr", "p_n_entropy", "led_bce_map"}
    assert total.item() > 0


def test_pretext_loss_mask_and_sample_weight() -> None:
    out, _ = maps(B=2)
    labels = torch.tensor([[1.0, float("nan"), 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    mask = torch.tensor([[True, False, True, True], [True, True, True, True]])
    total, parts = pretext_loss(out, labels, mask, AZ)
    assert torch.isfinite(total)
    # Weight only sample 1 -> the loss of sample 1 alone.
    only_second, _ = pretext_loss(out, labels, mask, AZ, sample_weight=torch.tensor([0.0, 1.0]))
    out1 = out.select(slice(1, None))
    second, _ = pretext_loss(out1, labels[1:], mask[1:], AZ)
    assert only_second.item() == pytest.approx(second.item(), rel=1e-5)


def test_pretext_loss_gradient_reaches_every_map() -> None:
    out, leaves = maps(requires_grad=True)
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]])
    total, _ = pretext_loss(out, labels, torch.ones(2, 4, dtype=torch.bool), AZ)
    total.backward()
    for name, leaf in leaves.items():
        assert leaf.grad is not None and leaf.grad.abs().sum() > 0, name


def test_pretext_loss_checks_shapes() -> None:
    out, _ = maps()
    with pytest.raises(ValueError, match="azimuths"):
        pretext_loss(out, torch.zeros(2, 4), torch.ones(2, 4, dtype=torch.bool), AZ[:3])
    with pytest.raises(ValueError, match="led_labels"):
        pretext_loss(out, torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.bool), AZ)


def test_position_target_disc() -> None:
    u, v = torch.tensor([100.0, 12.0]), torch.tensor([60.0, 300.0])
    target = position_target(u, v, (45, 80), 8, 20.0)
    assert target.shape == (2, 45, 80)
    assert target.max() <= 1.0 and target.min() >= 0.0
    expected_sum = math.pi * 10.0**2 / 64
    assert target[0].sum().item() == pytest.approx(expected_sum, rel=0.03)
    flat = int(target[0].flatten().argmax())
    assert (flat // 80, flat % 80) == (int(60 // 8), int(100 // 8))
    assert target[0, 7, 12].item() == 1.0  # the cell holding (u, v) lies fully inside the disc
    # NaN coordinates (robot not visible) give an empty map.
    assert position_target(torch.tensor([float("nan")]), torch.tensor([1.0]), (4, 4), 8).sum() == 0


def _hand_out(p_logit: torch.Tensor, psi_map: float, n: int = 4) -> ModelOutput:
    B, h, w = p_logit.shape
    return ModelOutput(
        p_logit=p_logit,
        p=torch.sigmoid(p_logit),
        sin=torch.full((B, h, w), math.sin(psi_map)),
        cos=torch.full((B, h, w), math.cos(psi_map)),
        led_logit=torch.zeros(B, n, h, w),
        led=torch.full((B, n, h, w), 0.5),
    )


@pytest.mark.parametrize("heading_weight", ["pred", "detached", "target"])
def test_upperbound_heading_term(heading_weight: str) -> None:
    p_logit = torch.zeros(1, 6, 8)
    u, v, vis = torch.tensor([20.0]), torch.tensor([20.0]), torch.tensor([True])
    for err, expected in ((0.0, 0.0), (math.pi / 2, 2.0), (math.pi, 4.0)):
        out = _hand_out(p_logit, 0.3 + err)
        _, parts = upperbound_loss(
            out,
            u,
            v,
            torch.tensor([0.3]),
            vis,
            8,
            heading_weight=heading_weight,  # type: ignore[arg-type]
        )
        assert parts["heading"].item() == pytest.approx(expected, abs=1e-5)


def test_a_detached_heading_weight_leaves_p_to_the_position_term() -> None:
    u, v, psi, vis = (
        torch.tensor([20.0]),
        torch.tensor([20.0]),
        torch.tensor([0.3]),
        torch.tensor([True]),
    )
    angles = (
        torch.rand(1, 6, 8, generator=torch.Generator().manual_seed(0)) * 6.0
    )  # varies per cell

    def p_gradient(weight: str, heading_factor: float) -> torch.Tensor:
        p_logit = torch.randn(1, 6, 8, generator=torch.Generator().manual_seed(1)).requires_grad_()
        out = _hand_out(p_logit, 0.0)
        out.sin, out.cos = torch.sin(angles), torch.cos(angles)
        total, _ = upperbound_loss(
            out,
            u,
            v,
            psi,
            vis,
            8,
            heading_weight=weight,
            heading_factor=heading_factor,  # type: ignore[arg-type]
        )
        (grad,) = torch.autograd.grad(total, p_logit)
        return grad

    # "pred": the heading term moves P too; "detached": P's gradient is the position term's alone.
    assert not torch.allclose(p_gradient("pred", 1.0), p_gradient("pred", 0.0))
    assert torch.allclose(p_gradient("detached", 1.0), p_gradient("detached", 0.0))


def test_upperbound_position_term_is_bce_against_target_on_visible_only() -> None:
    p_logit = torch.randn(3, 6, 8)
    u = torch.tensor([20.0, float("nan"), 40.0])
    v = torch.tensor([20.0, float("nan"), 12.0])
    vis = torch.tensor([True, False, True])
    out = _hand_out(p_logit, 0.0)
    _, parts = upperbound_loss(out, u, v, torch.tensor([0.0, float("nan"), 0.0]), vis, 8)
    target = position_target(u[vis], v[vis], (6, 8), 8, 20.0)
    expected = F.binary_cross_entropy_with_logits(p_logit[vis], target)
    assert parts["position"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert parts["n_visible"].item() == 2
    total_neg, parts_neg = upperbound_loss(out, u, v, torch.zeros(3), vis, 8, negatives=True)
    assert torch.isfinite(total_neg) and parts_neg["position"] != parts["position"]


def test_upperbound_without_visible_samples_is_zero_with_graph() -> None:
    model = MODELS["cpu_160x90"](4)
    out = model(torch.rand(2, 3, 90, 160))
    nan = torch.full((2,), float("nan"))
    total, parts = upperbound_loss(out, nan, nan, nan, torch.zeros(2, dtype=torch.bool), 4)
    assert total.item() == 0.0 and parts["n_visible"].item() == 0
    total.backward()  # must not raise


def test_upperbound_gradient_is_finite_on_a_model() -> None:
    model = MODELS["cpu_160x90"](4)
    out = model(torch.rand(2, 3, 90, 160))
    total, _ = upperbound_loss(
        out,
        torch.tensor([80.0, float("nan")]),
        torch.tensor([45.0, float("nan")]),
        torch.tensor([1.0, float("nan")]),
        torch.tensor([True, False]),
        model.stride,
        disc_diameter_px=5.0,
    )
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def _grads(**kw) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    out, leaves = maps(requires_grad=True, seed=3)
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    total, parts = pretext_loss(out, labels, torch.ones(2, 4, dtype=torch.bool), AZ, **kw)
    total.backward()
    return total, {k: v.grad.clone() for k, v in leaves.items()} | {"parts": parts}  # type: ignore[dict-item]


def test_heading_mix_zero_weighs_leds_uniformly_and_leaves_psi_alone() -> None:
    out, _ = maps(seed=3)
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    mask = torch.ones(2, 4, dtype=torch.bool)
    total, _ = pretext_loss(out, labels, mask, AZ, heading_mix=0.0)
    bce = F.binary_cross_entropy_with_logits(
        out.led_logit, labels[:, :, None, None].expand_as(out.led_logit), reduction="none"
    )
    p_n = torch.softmax(out.p_logit.flatten(1), 1).view_as(out.p_logit)
    expected = ((bce * p_n[:, None]).sum(dim=(2, 3)) / 4 / 4).sum(1).mean()
    assert total.item() == pytest.approx(expected.item(), rel=1e-5)
    _, grads = _grads(heading_mix=0.0)
    assert grads["sin_raw"].abs().max() == 0 and grads["cos_raw"].abs().max() == 0
    _, half = _grads(heading_mix=0.5)
    assert half["sin_raw"].abs().max() > 0
    with pytest.raises(ValueError, match="heading_mix"):
        pretext_loss(out, labels, mask, AZ, heading_mix=1.5)


def test_led_aux_trains_led_maps_only() -> None:
    """The auxiliary LED term changes the LED gradient, not that of P or Psi."""
    base_total, base = _grads()
    aux_total, aux = _grads(led_aux=0.5)
    for name in ("p_logit", "sin_raw", "cos_raw"):
        torch.testing.assert_close(aux[name], base[name])
    assert (aux["led_logit"] - base["led_logit"]).abs().max() > 1e-4
    parts = aux["parts"]
    assert parts["pretext"].item() == pytest.approx(base_total.item(), rel=1e-6)
    expected = base_total.item() + 0.5 * parts["led_aux"].item()
    assert aux_total.item() == pytest.approx(expected, rel=1e-6)


def test_led_mil_pools_led_maps_softly_and_leaves_p_and_psi_alone() -> None:
    base_total, base = _grads()
    mil_total, mil = _grads(led_mil=1.0, mil_sharpness=4.0)
    for name in ("p_logit", "sin_raw", "cos_raw"):
        torch.testing.assert_close(mil[name], base[name])
    assert (mil["led_logit"] - base["led_logit"]).abs().max() > 1e-4
    parts = mil["parts"]
    assert mil_total.item() == pytest.approx(base_total.item() + parts["led_mil"].item(), rel=1e-6)
    # The pooled logit of a map with one strong cell sits near that cell (soft max), so a lit LED
    # anywhere in the image explains an "on" label.
    out, _ = maps(B=1, n=1, h=4, w=4)
    out.led_logit = torch.full((1, 1, 4, 4), -6.0)
    out.led_logit[0, 0, 2, 1] = 6.0
    on, off = torch.ones(1, 1), torch.zeros(1, 1)
    mask = torch.ones(1, 1, dtype=torch.bool)
    az = torch.zeros(1)
    _, p_on = pretext_loss(out, on, mask, az, led_mil=1.0, mil_sharpness=8.0)
    _, p_off = pretext_loss(out, off, mask, az, led_mil=1.0, mil_sharpness=8.0)
    assert p_on["led_mil"] < 0.05 < 3.0 < p_off["led_mil"]


def _random_out(B: int = 2, h: int = 6, w: int = 8, n: int = 4, seed: int = 0) -> ModelOutput:
    g = torch.Generator().manual_seed(seed)
    p_logit = torch.randn(B, h, w, generator=g) * 3
    angle = torch.rand(B, h, w, generator=g) * 6.0
    led_logit = torch.randn(B, n, h, w, generator=g)
    return ModelOutput(
        p_logit=p_logit,
        p=torch.sigmoid(p_logit),
        sin=torch.sin(angle),
        cos=torch.cos(angle),
        led_logit=led_logit,
        led=torch.sigmoid(led_logit),
    )


def test_flip_consistency_is_zero_for_mirror_equivariant_maps() -> None:
    out = _random_out()
    # What an equivariant network gives for the mirror image: every map mirrored, sin negated.
    mirrored = ModelOutput(
        p_logit=out.p_logit.flip(-1),
        p=out.p.flip(-1),
        sin=-out.sin.flip(-1),
        cos=out.cos.flip(-1),
        led_logit=out.led_logit.flip(-1),
        led=out.led.flip(-1),
    )
    total, parts = flip_consistency(out, mirrored)
    assert total.item() == pytest.approx(0.0, abs=1e-6)
    assert parts["flip_p"].item() == pytest.approx(0.0, abs=1e-6)


def test_flip_consistency_penalizes_a_peak_beside_the_robot_in_image_space() -> None:
    # A robot at column 4 of 8 (mirror: column 3); P peaks one cell left of it in both images.
    p_logit = torch.full((1, 1, 8), -20.0)
    left = p_logit.clone()
    left[0, 0, 3] = 20.0  # image: one left of 4
    left_in_mirror = p_logit.clone()
    left_in_mirror[0, 0, 2] = 20.0  # mirror image: one left of 3
    zeros = torch.zeros(1, 1, 8)
    leds = torch.zeros(1, 4, 1, 8)

    def out_for(logit: torch.Tensor) -> ModelOutput:
        return ModelOutput(logit, torch.sigmoid(logit), zeros, zeros + 1, leds, leds + 0.5)

    _, parts = flip_consistency(out_for(left), out_for(left_in_mirror))
    assert parts["flip_p"].item() == pytest.approx(math.log(2), rel=1e-4)  # disjoint: the maximum
    # Peaks at the mirror-consistent place (column 4 in the image, 3 in the mirror): none.
    at = p_logit.clone()
    at[0, 0, 4] = 20.0
    at_in_mirror = p_logit.clone()
    at_in_mirror[0, 0, 3] = 20.0
    _, parts = flip_consistency(out_for(at), out_for(at_in_mirror))
    assert parts["flip_p"].item() == pytest.approx(0.0, abs=1e-6)


def test_an_unknown_label_does_not_pull_the_heading_toward_its_led() -> None:
    # Every LED read equally well; LED 1's label unknown. Dropping its term leaves a zero-loss
    # direction: the heading that minimizes the loss is that LED's azimuth. Imputing the frame's
    # mean known BCE there leaves no direction better than another.
    psis = torch.deg2rad(torch.arange(-180.0, 180.0, 1.0))
    k = psis.numel()
    out = ModelOutput(
        p_logit=torch.zeros(k, 1, 1),
        p=torch.full((k, 1, 1), 0.5),
        sin=torch.sin(psis)[:, None, None] * 0.8,
        cos=torch.cos(psis)[:, None, None] * 0.8,
        led_logit=torch.full((k, 4, 1, 1), 3.0),
        led=torch.sigmoid(torch.full((k, 4, 1, 1), 3.0)),
    )
    labels = torch.ones(1, 4)
    mask = torch.tensor([[True, False, True, True]])

    def losses(masked: str) -> torch.Tensor:
        return torch.stack([
            pretext_loss(out.select(slice(i, i + 1)), labels, mask, AZ, masked=masked)[0]
            for i in range(k)
        ])  # fmt: skip

    dropped, imputed = losses("drop"), losses("impute")
    best = math.degrees(psis[int(dropped.argmin())].item())
    assert abs(math.remainder(best - math.degrees(AZ[1]), 360.0)) < 1.0
    assert dropped.max() - dropped.min() > 0.01
    assert (imputed.max() - imputed.min()).item() < 1e-6
    # With every label known the two agree; an unknown label's map gets no gradient.
    everything = torch.ones(1, 4, dtype=torch.bool)
    one = out.select(slice(0, 1))
    assert pretext_loss(one, labels, everything, AZ)[0].item() == pytest.approx(
        pretext_loss(one, labels, everything, AZ, masked="impute")[0].item()
    )
    leaf = torch.full((1, 4, 1, 1), 3.0, requires_grad=True)
    one = dataclasses.replace(one, led_logit=leaf, led=torch.sigmoid(leaf))
    pretext_loss(one, labels, mask, AZ, masked="impute")[0].backward()
    assert leaf.grad[0, 1].abs().item() == 0.0 and leaf.grad[0, 0].abs().item() > 0
    with pytest.raises(ValueError, match="masked"):
        pretext_loss(one, labels, mask, AZ, masked="zero")  # type: ignore[arg-type]
