"""Variants measured and dropped are gone from the code, the forms and the manual (the notebook
in docs/notebook/ keeps their measurements, git their code)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRUNED = (
    "p_norm", "heading_start_epochs", "heading_ramp_epochs", "heading_mix", "flip_consistency",
    "flip_start_epochs", "masked_labels", "ema_decay", "WeightAverage", "cpu_192x108",
    "cpu_128x72_flat", "cpu_160x90_wide", "heading_weight", "recipe_loss", "recipe_model",
)  # fmt: skip


def searched() -> list[Path]:
    files = [ROOT / "README.md", *ROOT.glob("docs/*.md")]
    for folder in ("ledpretext", "app", "static", "tests", "benchmarks"):
        files += [p for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".js", ".html")]
    return [p for p in files if p.name != Path(__file__).name and "out" not in p.parts]


def test_no_pruned_name_is_left() -> None:
    pattern = re.compile(r"\b(" + "|".join(PRUNED) + r")\b")
    found = [
        f"{path.relative_to(ROOT)}:{k}: {match.group(1)}"
        for path in searched()
        for k, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
        if (match := pattern.search(line))
    ]
    assert not found, "\n".join(found)


def test_the_losses_and_readouts_take_no_temperature() -> None:
    for name in ("losses.py", "readout.py"):
        assert "temperature:" not in (ROOT / "ledpretext" / name).read_text(), name
