"""Synthetic two-robot recordings: a textured lab, RoboMaster-like robots with LEDs, MCAP output.

`generate(SynthConfig(...), "out.mcap")` writes a recording the reader indexes like a real one,
and returns the renderer's own truth per frame. See docs/synthetic-data.md.
"""

from ledpretext.synth.faults import FaultConfig
from ledpretext.synth.generate import (
    SynthConfig,
    generate,
    geometric_truth,
    prepare,
    render_frame,
    truth_path,
    write_truth,
)
from ledpretext.synth.preview import contact_sheet
from ledpretext.synth.render import Frame, Lighting, Renderer, RobotInView, RobotState, base_pose
from ledpretext.synth.scene import Scene, build_scene

__all__ = [
    "FaultConfig",
    "Frame",
    "Lighting",
    "Renderer",
    "RobotInView",
    "RobotState",
    "Scene",
    "SynthConfig",
    "base_pose",
    "build_scene",
    "contact_sheet",
    "generate",
    "geometric_truth",
    "prepare",
    "render_frame",
    "truth_path",
    "write_truth",
]
