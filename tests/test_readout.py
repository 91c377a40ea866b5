"""Readouts: normalization, argmax position, circular-mean heading, LED probabilities."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ledpretext.model import MODELS
from ledpretext.readout import (
    Readout,
    ReadoutResult,
    flip_average,
    heading,
    led_probabilities,
    normalize_p,
    position,
    presence,
    wrap_angle,
)


def test_normalized_map_sums_to_one_and_follows_the_logits() -> None:
    logit = torch.randn(3, 5, 7) * 4
    p_n = normalize_p(logit)
    assert torch.allclose(p_n.sum(dim=(1, 2)), torch.ones(3), atol=1e-6)
    assert (p_n >= 0).all()
    assert (p_n.flatten(1).argmax(1) == logit.flatten(1).argmax(1)).all()


def test_presence_is_the_certainty_of_the_surest_led() -> None:
    led_prob = torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.5, 0.95, 0.4, 0.5], [0.02, 0.5, 0.5, 0.9]])
    assert torch.allclose(presence(led_prob), torch.tensor([0.0, 0.9, 0.96]))


def test_position_returns_cell_centre() -> None:
    p_logit = torch.full((2, 45, 80), -10.0)
    p_logit[0, 10, 30] = 3.0
    p_logit[1, 44, 0] = 3.0
    uv = position(p_logit, 8)
    assert uv.tolist() == [[30.5 * 8, 10.5 * 8], [0.5 * 8, 44.5 * 8]]
    # Anisotropic stride (sy, sx).
    assert position(p_logit[:1], (4, 8)).tolist() == [[30.5 * 8, 10.5 * 4]]


def test_position_reads_the_logits_where_sigmoid_saturates() -> None:
    # Both cells have P = sigmoid(logit) = 1.0 exactly in float32; the argmax of P would take the
    # first (top-left) one. The logits keep them apart.
    p_logit = torch.full((1, 4, 6), -5.0)
    p_logit[0, 0, 0], p_logit[0, 3, 5] = 30.0, 40.0
    assert torch.sigmoid(p_logit)[0, 0, 0] == torch.sigmoid(p_logit)[0, 3, 5] == 1.0
    assert position(p_logit, 8).tolist() == [[5.5 * 8, 3.5 * 8]]
    assert position(p_logit, 8, refine=True).tolist() == [[5.5 * 8, 3.5 * 8]]


def test_refined_position_moves_toward_heavier_neighbour() -> None:
    p_logit = torch.full((1, 10, 10), -30.0)
    p_logit[0, 5, 5], p_logit[0, 5, 6] = 5.0, 5.0 - 1e-3  # argmax at (5, 5), tied with its right
    p_logit[0, 0, 0] = 4.9  # a far blob must not pull the estimate
    u, v = position(p_logit, 8, refine=True)[0].tolist()
    assert u == pytest.approx(6.0 * 8, abs=0.1) and v == pytest.approx(5.5 * 8)
    # A single peak at the border stays at its cell centre.
    q = torch.full((1, 4, 4), -30.0)
    q[0, 0, 0] = 5.0
    assert position(q, 8, refine=True)[0].tolist() == [4.0, 4.0]


def test_heading_circular_mean_at_the_seam() -> None:
    p_n = torch.zeros(1, 1, 2)
    p_n[0, 0, :] = 0.5
    angles = torch.tensor([math.radians(179.0), math.radians(-179.0)])
    psi = heading(p_n, torch.sin(angles).reshape(1, 1, 2), torch.cos(angles).reshape(1, 1, 2))
    assert abs(abs(psi.item()) - math.pi) < 1e-5  # 180 deg, not 0
    assert (psi >= -math.pi).all() and (psi < math.pi).all()  # [-pi, pi) in float32


@settings(max_examples=50, deadline=None)
@given(st.floats(-math.pi, math.pi - 1e-3))
def test_heading_of_a_uniform_map_is_the_map_angle(angle: float) -> None:
    p_n = torch.full((1, 3, 4), 1 / 12)
    sin = torch.full((1, 3, 4), math.sin(angle)) * 0.7
    cos = torch.full((1, 3, 4), math.cos(angle)) * 0.7
    psi = heading(p_n, sin, cos).item()
    assert abs(wrap_angle(torch.tensor(psi - angle)).item()) < 1e-4


def test_led_probabilities_weight_by_p_n() -> None:
    p_n = torch.zeros(1, 2, 2)
    p_n[0, 0, 1] = 0.75
    p_n[0, 1, 0] = 0.25
    led = torch.zeros(1, 2, 2, 2)
    led[0, 0, 0, 1], led[0, 0, 1, 0] = 1.0, 0.0
    led[0, 1] = 0.4
    assert torch.allclose(led_probabilities(p_n, led), torch.tensor([[0.75, 0.4]]))


def test_readout_on_a_model_output() -> None:
    model = MODELS["cpu_160x90"](4).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 90, 160))
    res = Readout(stride=model.stride)(out)
    assert res.uv.shape == (2, 2) and res.psi.shape == (2,) and res.led_prob.shape == (2, 4)
    assert res.presence.shape == (2,) and ((res.presence >= 0) & (res.presence <= 1)).all()
    assert (res.uv[:, 0] < 160).all() and (res.uv[:, 1] < 90).all()
    assert ((res.psi >= -math.pi) & (res.psi < math.pi)).all()


def _result(
    u: float, v: float, psi_deg: float, leds: list[float], p_n: torch.Tensor
) -> ReadoutResult:
    return ReadoutResult(
        uv=torch.tensor([[u, v]]),
        psi=torch.tensor([math.radians(psi_deg)]),
        led_prob=torch.tensor([leds]),
        p_n=p_n[None],
        presence=presence(torch.tensor([leds])),
    )


def test_flip_average_cancels_an_offset_tied_to_the_image_side() -> None:
    # A reader that sits 8 px left of the robot in every image: at u=40 in the image, at
    # 128 - 40 = 88 in the mirror image, it answers 32 and 80; mapped back, 32 and 48: mean 40.
    p_n = torch.zeros(3, 4)
    p_n[1, 0] = 1.0
    direct = _result(32.0, 20.0, 30.0, [0.9, 0.1, 0.8, 0.2], p_n)
    mirrored = _result(80.0, 22.0, -50.0, [0.7, 0.3, 0.4, 0.6], p_n)
    perm = torch.tensor([0, 1, 3, 2])  # bf, bb stay; tl <-> tr
    both = flip_average(direct, mirrored, 128.0, perm)
    assert torch.allclose(both.uv, torch.tensor([[40.0, 21.0]]))
    # Headings 30 and -(-50) = 50 deg: circular mean 40 deg.
    assert math.isclose(math.degrees(float(both.psi)), 40.0, abs_tol=1e-4)
    # tl is read as the mirror's tr and vice versa; presence is that of the averaged LEDs.
    assert torch.allclose(both.led_prob, torch.tensor([[0.8, 0.2, 0.7, 0.3]]))
    assert torch.allclose(both.presence, torch.tensor([0.6]))
    # P_n of the mirror image is flipped back: its mass at column 0 lands on column 3.
    assert math.isclose(float(both.p_n[0, 1, 0]), 0.5) and math.isclose(
        float(both.p_n[0, 1, 3]), 0.5
    )


def test_flip_average_at_the_heading_seam() -> None:
    p_n = torch.full((2, 2), 0.25)
    # 170 deg and the mirror's 175 deg, mapped back to -175: the circular mean is 177.5 deg,
    # where averaging the numbers would give -2.5.
    direct = _result(10.0, 10.0, 170.0, [0.5], p_n)
    mirrored = _result(10.0, 10.0, 175.0, [0.5], p_n)
    both = flip_average(direct, mirrored, 20.0, torch.tensor([0]))
    assert math.isclose(math.degrees(float(both.psi)), 177.5, abs_tol=1e-4)
