"""A checkpoint's network ready for single frames, and the maps + readouts of one frame.

Frames are preprocessed exactly as training does (`data.decode_frame` at the model's input size,
then `data.apply_self_mask` with the checkpoint's mask); readouts are `ledpretext.readout`'s.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ledpretext import readout
from ledpretext.checkpoint import Checkpoint, load_checkpoint
from ledpretext.data import DataConfig, apply_self_mask, decode_frame
from ledpretext.evaluate import load_model
from ledpretext.model import LedFCN

MAP_KEYS = ("p", "p_n", "sin", "cos", "led")


@dataclass
class FrameMaps:
    """One frame's maps on the output grid (h, w) and its readouts (input pixels)."""

    p: np.ndarray  # (h, w) sigmoid presence
    p_n: np.ndarray  # (h, w) normalized belief (sums to one)
    sin: np.ndarray  # (h, w)
    cos: np.ndarray  # (h, w)
    led: np.ndarray  # (n, h, w) LED-on probabilities per cell
    uv: np.ndarray  # (2,) predicted (u, v) [model input px]
    psi: float  # predicted heading [rad]
    led_prob: np.ndarray  # (n,) predicted LED-on probabilities
    stride: tuple[int, int]  # (sy, sx) [input px per cell]
    input_size: tuple[int, int]  # (W, H) of the model input

    @property
    def grid(self) -> tuple[int, int]:
        return self.p.shape  # type: ignore[return-value]

    @property
    def presence(self) -> float:
        """The "peer in view" score of the readout (`readout.presence`)."""
        return float(readout.presence(torch.from_numpy(self.led_prob)[None])[0])

    @property
    def in_view(self) -> bool:
        """Whether the model says the peer is in view (`readout.PRESENCE_THRESHOLD`)."""
        return self.presence >= readout.PRESENCE_THRESHOLD

    def psi_map(self) -> np.ndarray:
        """Per-cell heading atan2(S, C) [rad]."""
        return np.arctan2(self.sin, self.cos)

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = {k: getattr(self, k).astype(np.float16) for k in MAP_KEYS}
        np.savez(
            buf,
            **arrays,
            uv=self.uv.astype(np.float32),
            psi=np.float32(self.psi),
            led_prob=self.led_prob.astype(np.float32),
            stride=np.array(self.stride, np.int32),
            input_size=np.array(self.input_size, np.int32),
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> FrameMaps:
        with np.load(io.BytesIO(data)) as z:
            return cls(
                **{k: z[k].astype(np.float32) for k in MAP_KEYS},
                uv=z["uv"].astype(np.float64),
                psi=float(z["psi"]),
                led_prob=z["led_prob"].astype(np.float64),
                stride=(int(z["stride"][0]), int(z["stride"][1])),
                input_size=(int(z["input_size"][0]), int(z["input_size"][1])),
            )


@dataclass
class LoadedModel:
    """A checkpoint's network in eval mode with what preprocessing and readouts need."""

    path: Path
    checkpoint: Checkpoint
    model: LedFCN
    self_mask: tuple[float, float, float, float] | None
    device: torch.device
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.model.input_size)  # type: ignore[return-value]

    @property
    def led_names(self) -> tuple[str, ...]:
        return self.checkpoint.robot.led_names

    def preprocess(self, jpegs: Sequence[bytes]) -> torch.Tensor:
        """JPEG frames -> (B, 3, H, W) float [0, 1], as training decodes and masks them."""
        images = np.stack([decode_frame(j, self.input_size) for j in jpegs])
        apply_self_mask(images, self.self_mask)
        return torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)

    @torch.no_grad()
    def maps(self, jpegs: Sequence[bytes]) -> list[FrameMaps]:
        batch = self.preprocess(jpegs).to(self.device)
        with self.lock:  # one forward at a time per model: CPU threads are few
            out = self.model(batch)
        p_n = readout.normalize_p(out.p_logit)
        uv = readout.position(out.p_logit, self.model.stride)
        psi = readout.heading(p_n, out.sin, out.cos)
        led_prob = readout.led_probabilities(p_n, out.led)
        sy, sx = readout.stride_pair(self.model.stride)
        arrays = {
            "p": out.p.cpu().numpy(),
            "p_n": p_n.cpu().numpy(),
            "sin": out.sin.cpu().numpy(),
            "cos": out.cos.cpu().numpy(),
            "led": out.led.cpu().numpy(),
        }
        uv_np, psi_np, led_np = uv.cpu().numpy(), psi.cpu().numpy(), led_prob.cpu().numpy()
        return [
            FrameMaps(
                **{k: v[i].astype(np.float32) for k, v in arrays.items()},
                uv=uv_np[i].astype(np.float64),
                psi=float(psi_np[i]),
                led_prob=led_np[i].astype(np.float64),
                stride=(sy, sx),
                input_size=self.input_size,
            )
            for i in range(len(jpegs))
        ]


def load(path: Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Load a checkpoint file for inference (raises CheckpointError with a one-line message)."""
    ckpt = load_checkpoint(path)
    device = torch.device(device)
    model = load_model(ckpt, device)
    data = ckpt.config.get("data", {})
    mask = data["self_mask"] if "self_mask" in data else DataConfig().self_mask
    self_mask = None if mask is None else tuple(float(x) for x in mask)
    return LoadedModel(
        path=Path(path),
        checkpoint=ckpt,
        model=model,
        self_mask=self_mask,  # type: ignore[arg-type]
        device=device,
    )
