"""The audit benchmark's reporting: what it says about the exclusion list and the clean twin
(no training, no recordings)."""

from __future__ import annotations

import pandas as pd
import pytest
from bench_support import load_benchmark

from ledpretext.audit.findings import Finding


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_audit")


def errors(uv: float, psi: float) -> dict[str, float]:
    return {"E_uv_median": uv, "E_psi_median": psi}


def test_the_verdict_counts_seeds_where_the_list_lowered_each_error(bench) -> None:
    models = {
        "start model": errors(30.0, 20.0),
        "without, seed 0": errors(29.0, 25.0),
        "with exclusions, seed 0": errors(27.0, 21.0),
        "without, seed 1": errors(28.0, 26.0),
        "with exclusions, seed 1": errors(28.0, 22.0),  # a tie is not lower
        "clean labels, seed 0": errors(1.0, 1.0),  # a control, not a pair
        "without, mean": errors(28.5, 25.5),
        "with exclusions, mean": errors(27.5, 21.5),
    }
    verdict = bench.list_verdict(models)
    assert "E_uv lower in 1 of 2 seed(s) (means 28.5 -> 27.5 px)" in verdict
    assert "E_psi lower in 2 of 2 seed(s) (means 25.5 -> 21.5 deg)" in verdict
    assert "hidden" not in verdict  # no unhidden figures given, none reported
    single = bench.list_verdict({"without": errors(3, 2), "with exclusions": errors(4, 1)})
    assert single == "with the list: E_uv lower in 0 of 1 seed(s); E_psi lower in 1 of 1 seed(s)"
    assert bench.list_verdict({"start model": errors(1, 1)}) == ""


def test_clean_twin_findings_count_the_led_messages_behind_the_rows(bench) -> None:
    truth = pd.DataFrame(
        {"peer_pixels": [50, 0, 40], "occluded_fraction": [0.0, float("nan"), 0.2]}
    )

    def finding(kind: str, row: int) -> Finding:
        return Finding(kind=kind, score=0.99, explanation="", row=row)

    found = [finding("led_label", 0), finding("led_label", 2), finding("projected_inside", 1)]
    summary = {"led_labels": [{"messages": 400, "flagged_messages": 1}, {"messages": 380, "flagged_messages": 0}]}  # fmt: skip
    twin = bench.clean_findings(found, truth, summary)
    assert twin["false"] == {"led_label": 2}
    assert twin["hidden_peer"] == 1  # the peer is in view but not drawn: the model is right
    assert twin["led_messages"] == {"flagged": 1, "judged": 780}
    assert bench.clean_findings(found, truth)["led_messages"] == {"flagged": 0, "judged": 0}


def test_the_training_report_says_how_many_frames_show_the_peer(bench, capsys) -> None:
    def measured(**extra: float) -> dict[str, float]:
        ci = {"E_uv_median_lo": 27.0, "E_uv_median_hi": 31.0, "E_psi_median_lo": 18.0}
        return {**errors(29.0, 20.0), **ci, "E_psi_median_hi": 22.0, "led_auc": 0.9, **extra}

    shown = {"n_visible": 335.0, "n_unhidden": 107}
    unhidden = {"E_uv_median_unhidden": 25.0, "E_psi_median_unhidden": 17.0}
    bench.report_training("1 frame", {"twin": {"without": measured(**shown, **unhidden)}}, 60, "r")
    assert (
        "335 frames in view, 107 of them with the peer at most 5% hidden" in capsys.readouterr().out
    )
    bench.report_training("1 frame", {"room": {"without": measured()}}, 60, "r")  # no truth file
    assert "frames in view" not in capsys.readouterr().out
