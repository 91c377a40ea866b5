"""Losses on hand-made maps: LED weights, pretext loss, position target, upperbound loss."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from ledpretext.losses import (
    Clamp,
    contrastive_mil,
    led_weights,
    position_target,
    pretext_loss,
    smooth_p,
    uninformed_bce,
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


def test_pretext_loss_names_its_parts() -> None:
    out, _ = maps(B=2)
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    mask = torch.ones(2, 4, dtype=torch.bool)
    total, parts = pretext_loss(
        out, labels, mask, AZ, clamp="shifted", led_names=["bf", "bb", "tl", "tr"]
    )
    assert set(parts) >= {"pretext", "pretext/bf", "pretext/tr", "p_n_entropy", "led_bce_map"}
    per_led = sum(parts[f"pretext/{k}"] for k in ("bf", "bb", "tl", "tr"))
    assert per_led.item() == pytest.approx(parts["pretext"].item(), rel=1e-6)
    assert total.item() == pytest.approx(parts["pretext"].item(), rel=1e-6)


def test_pretext_loss_masks_unknown_labels_and_averages_the_batch() -> None:
    out, _ = maps(B=2)
    labels = torch.tensor([[1.0, float("nan"), 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    mask = torch.tensor([[True, False, True, True], [True, True, True, True]])
    total, parts = pretext_loss(out, labels, mask, AZ)
    assert torch.isfinite(total) and parts["pretext/1"].isfinite()
    single = [
        pretext_loss(out.select(slice(i, i + 1)), labels[i : i + 1], mask[i : i + 1], AZ)[0]
        for i in range(2)
    ]
    assert total.item() == pytest.approx(float(sum(single)) / 2, rel=1e-5)
    # The unknown label's map gets no gradient from the frame.
    leaf = out.led_logit.detach().clone().requires_grad_()
    pretext_loss(dataclasses.replace(out, led_logit=leaf), labels, mask, AZ)[0].backward()
    assert leaf.grad[0, 1].abs().max() == 0 and leaf.grad[0, 0].abs().max() > 0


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


def test_upperbound_heading_term() -> None:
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

    def p_gradient(heading: torch.Tensor) -> torch.Tensor:
        p_logit = torch.randn(1, 6, 8, generator=torch.Generator().manual_seed(1)).requires_grad_()
        out = _hand_out(p_logit, 0.0)
        out.sin, out.cos = torch.sin(heading), torch.cos(heading)
        total, _ = upperbound_loss(out, u, v, psi, vis, 8)
        (grad,) = torch.autograd.grad(total, p_logit)
        return grad

    # P's gradient is the position term's alone, whatever the heading maps read.
    assert torch.allclose(p_gradient(angles), p_gradient(angles * 0 + 0.3))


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


def _pair_out(a: torch.Tensor, b: torch.Tensor) -> ModelOutput:
    """Two frames (one LED) whose LED maps are `a` and `b` (h, w); the other maps flat."""
    led = torch.stack([a, b])[:, None]
    zeros = torch.zeros(2, *a.shape)
    return ModelOutput(zeros, zeros + 0.5, zeros, zeros + 1, led, torch.sigmoid(led))


def test_contrastive_mil_asks_the_on_frame_to_pool_higher() -> None:
    background = torch.randn(4, 5, generator=torch.Generator().manual_seed(0))
    lit = background.clone()
    lit[2, 3] += 8.0  # the lit LED in the first frame only
    out = _pair_out(lit, background)
    mask = torch.ones(2, 1, dtype=torch.bool)
    on_off = contrastive_mil(out.led_logit, torch.tensor([[1.0], [0.0]]), mask, 1, 4.0)
    off_on = contrastive_mil(out.led_logit, torch.tensor([[0.0], [1.0]]), mask, 1, 4.0)
    assert on_off.item() < 0.1 < 2.0 < off_on.item()
    # The same background in both frames cancels: a constant added to both changes nothing, and a
    # pair of two empty frames has the chance value whatever the background.
    shifted = contrastive_mil(out.led_logit + 3.0, torch.tensor([[1.0], [0.0]]), mask, 1, 4.0)
    assert shifted.item() == pytest.approx(on_off.item(), rel=1e-5)
    empty = _pair_out(background, background)
    chance = contrastive_mil(empty.led_logit, torch.tensor([[1.0], [0.0]]), mask, 1, 4.0)
    assert chance.item() == pytest.approx(math.log(2), rel=1e-6)
    # Pairs whose labels agree add nothing.
    same = contrastive_mil(out.led_logit, torch.tensor([[1.0], [1.0]]), mask, 1, 4.0)
    assert same.item() == 0.0


def test_led_mil_trains_led_maps_only() -> None:
    out, leaves = maps(B=4, requires_grad=True, seed=3)
    labels = torch.tensor([[1.0, 0, 1, 0], [0.0, 0, 1, 1], [0.0, 1, 1, 0], [1.0, 1, 0, 1]])
    mask = torch.ones(4, 4, dtype=torch.bool)
    base, _ = pretext_loss(out, labels, mask, AZ, pairs=2)
    grads = torch.autograd.grad(base, list(leaves.values()), retain_graph=True)
    with_mil, parts = pretext_loss(out, labels, mask, AZ, pairs=2, led_mil=1.0)
    mil_grads = torch.autograd.grad(with_mil, list(leaves.values()))
    for name, g, h in zip(leaves, grads, mil_grads, strict=True):
        if name == "led_logit":
            assert (g - h).abs().max() > 1e-4
        else:
            torch.testing.assert_close(g, h)
    assert with_mil.item() == pytest.approx(base.item() + parts["led_mil"].item(), rel=1e-6)


def test_the_baseline_stops_confident_ignorance_from_pushing_p_away() -> None:
    """Two cells; the LED maps know nothing at either, but are confident at cell 0 (the salient
    robot) and say 1/2 at cell 1. Over both labels, the paper's loss pushes P off cell 0; with the
    uninformed baseline P's gradient averages to zero, and a cell that reads the LED attracts P."""
    z = torch.tensor([3.0, 0.0])

    def p_grad(led_logit: torch.Tensor, label: float, prior: torch.Tensor | None) -> torch.Tensor:
        p_logit = torch.zeros(1, 1, 2, requires_grad=True)
        out = ModelOutput(
            p_logit, torch.sigmoid(p_logit), torch.zeros(1, 1, 2), torch.ones(1, 1, 2),
            led_logit.reshape(1, 1, 1, 2), torch.sigmoid(led_logit).reshape(1, 1, 1, 2),
        )  # fmt: skip
        y, m = torch.tensor([[label]]), torch.ones(1, 1, dtype=torch.bool)
        total, _ = pretext_loss(out, y, m, torch.zeros(1), led_prior=prior)
        (grad,) = torch.autograd.grad(total, p_logit)
        return grad.flatten()

    prior = torch.tensor([0.5])
    paper = p_grad(z, 1.0, None) + p_grad(z, 0.0, None)
    assert paper[0] > 0  # descent lowers P's logit at the confident cell
    baseline = p_grad(z, 1.0, prior) + p_grad(z, 0.0, prior)
    torch.testing.assert_close(baseline, torch.zeros(2))
    # A cell that reads the LED (logit follows the label) draws P to it.
    read = p_grad(torch.tensor([3.0, 0.0]), 1.0, prior) + p_grad(
        torch.tensor([-3.0, 0.0]), 0.0, prior
    )
    assert read[0] < 0
    # The LED maps' own gradient is the paper's either way.
    leaf = z.clone().requires_grad_()
    out = ModelOutput(torch.zeros(1, 1, 2), torch.full((1, 1, 2), 0.5), torch.zeros(1, 1, 2),
                      torch.ones(1, 1, 2), leaf.reshape(1, 1, 1, 2),
                      torch.sigmoid(leaf).reshape(1, 1, 1, 2))  # fmt: skip
    args = (torch.tensor([[1.0]]), torch.ones(1, 1, dtype=torch.bool), torch.zeros(1))
    (g_paper,) = torch.autograd.grad(pretext_loss(out, *args)[0], leaf, retain_graph=True)
    (g_base,) = torch.autograd.grad(pretext_loss(out, *args, led_prior=prior)[0], leaf)
    torch.testing.assert_close(g_paper, g_base)
    assert uninformed_bce(torch.zeros(1, 1, 1, 1), prior).item() == pytest.approx(math.log(2))
