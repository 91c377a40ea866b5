"""Readouts of a network over decoded frames: position, heading, LED probabilities, presence."""

from __future__ import annotations

import numpy as np
import torch

from ledpretext import readout
from ledpretext.data import FrameSet
from ledpretext.model import LedFCN


def resolve_device(name: str) -> torch.device:
    """ "auto" = cuda if available, else the CPU; otherwise torch's own device name."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@torch.no_grad()
def predict(
    model: LedFCN,
    frames: FrameSet,
    batch_size: int = 64,
    device: torch.device | None = None,
    refine: bool = False,
    flip_mirror: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Readouts for every frame: position (u, v) [input px], heading psi [rad], LED probabilities
    (N, n) and the presence score (N,).

    `flip_mirror` (the LED mirror permutation, `augment.mirror_permutation_for`) turns on the
    test-time flip: each frame is also read mirrored and the two readouts averaged
    (`readout.flip_average`).
    """
    device = device or next(model.parameters()).device
    model.eval()
    keys = ("u", "v", "psi", "leds", "presence")
    outputs: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    read = readout.Readout(model.stride, refine=refine)
    mirror = None if flip_mirror is None else torch.as_tensor(flip_mirror, device=device)
    for start in range(0, len(frames), batch_size):
        idx = torch.arange(start, min(start + batch_size, len(frames)))
        image = frames.network_images(idx, device)
        result = read(model(image))
        if mirror is not None:
            mirrored = read(model(image.flip(-1)))
            result = readout.flip_average(result, mirrored, float(image.shape[-1]), mirror)
        outputs["u"].append(result.uv[:, 0].cpu().numpy())
        outputs["v"].append(result.uv[:, 1].cpu().numpy())
        outputs["psi"].append(result.psi.cpu().numpy())
        outputs["leds"].append(result.led_prob.cpu().numpy())
        outputs["presence"].append(result.presence.cpu().numpy())
    if not len(frames):
        n = frames.leds.shape[1]
        empty = {k: np.zeros(0) for k in keys}
        return empty | {"leds": np.zeros((0, n))}
    return {k: np.concatenate(v) for k, v in outputs.items()}
