"""The dashboard's models: `ledpretext.predictor.Predictor`s loaded from checkpoint files.

Frames are preprocessed and read out exactly as training and `ledpretext eval` do, because all of
them go through the one `Predictor`.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ledpretext.predictor import Backend, FrameMaps, Predictor

LoadedModel = Predictor  # the name the dashboard's services use for a loaded checkpoint

__all__ = ["FrameMaps", "LoadedModel", "load"]


def load(path: Path, device: str | torch.device = "cpu", backend: Backend = "auto") -> LoadedModel:
    """Load a checkpoint file for inference (raises CheckpointError with a one-line message)."""
    return Predictor.from_checkpoint(path, backend=backend, device=device)
