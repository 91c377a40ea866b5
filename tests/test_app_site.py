"""The dashboard's test site (a tiny recording, a 1-epoch checkpoint and its evaluation, built once
per session) and unit tests of the app's pure parts: paths, overlays, map cache, sample tables.

`test_app.py` and `test_browser.py` import `dashboard_site` from here.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.paths import NotListed, PathRefused, list_ids, resolve_id
from app.services.cache import MapCache
from app.services.inference import FrameMaps
from app.services.overlay import ViewOptions, arrow_direction, render_view
from app.services.samples import SampleTable, parse_range

# ============================================================================================
# The site: data/tiny.mcap, runs/tiny/{best,last}.safetensors + eval/all, runs/twoled/two.safetensors
# ============================================================================================


@dataclass(frozen=True)
class Site:
    root: Path
    data: Path
    runs: Path
    recording: str  # id of the recording (relative to data)
    checkpoint: str  # id of the trained checkpoint (relative to runs)
    mismatch: str  # id of a checkpoint with another LED layout
    eval: str  # id of the evaluation of `checkpoint` on all frames of `recording`


_site: Site | None = None
_site_lock = threading.Lock()


def build_site(root: Path) -> Site:
    """Write the site below `root` (about 20 s on 2 cores)."""
    from ledpretext.checkpoint import load_checkpoint, save_checkpoint
    from ledpretext.config import OptimConfig, TrainConfig
    from ledpretext.data import DataConfig, SplitConfig
    from ledpretext.evaluate import EvalConfig, evaluate
    from ledpretext.model import ModelConfig, build_model
    from ledpretext.synth import SynthConfig, generate
    from ledpretext.train import train

    data, runs = root / "data", root / "runs"
    data.mkdir(parents=True)
    recording = data / "tiny.mcap"
    generate(
        SynthConfig(minutes=0.75, seed=3, width=160, height=90, peer_bias=0.8),
        recording,
        progress=False,
    )
    run = runs / "tiny"
    train(
        TrainConfig(
            recipe="none",
            data=DataConfig(
                recordings=(recording,),
                split=SplitConfig(block_s=10, val_share=0.2, test_share=0.2, guard_s=1),
            ),
            model=ModelConfig(builder="cpu_160x90"),
            optim=OptimConfig(epochs=1, batch_size=16, lr=3e-3, warmup_epochs=0.2),
            run_dir=run,
            progress=False,
        ),
        stop_after=None,
    )
    evaluate(
        EvalConfig(
            checkpoint=run / "best.safetensors",
            recordings=(recording,),
            split="all",
            bootstrap=50,
            progress=False,
        )
    )
    # Same network, two LEDs: it must be refused on the 4-LED recording.
    ckpt = load_checkpoint(run / "best.safetensors")
    two = dataclasses.replace(ckpt.robot, leds=ckpt.robot.leds[:2])
    config = dict(ckpt.config, model=dict(ckpt.config["model"], n_leds=2))
    small = build_model(ModelConfig(builder="cpu_160x90", n_leds=2))
    save_checkpoint(runs / "twoled" / "two.safetensors", small, config, two, 1)
    return Site(
        root=root,
        data=data,
        runs=runs,
        recording="tiny.mcap",
        checkpoint="tiny/best.safetensors",
        mismatch="twoled/two.safetensors",
        eval="tiny/eval/all",
    )


def dashboard_site(tmp_path_factory: pytest.TempPathFactory) -> Site:
    """The session's site, built on first use (shared by every dashboard test module)."""
    global _site
    with _site_lock:
        if _site is None:
            _site = build_site(tmp_path_factory.mktemp("dashboard_site"))
        return _site


# ============================================================================================
# Paths: hostile ids are refused before anything is opened
# ============================================================================================


@pytest.mark.parametrize(
    "bad",
    [
        "../tiny.mcap",
        "sub/../../tiny.mcap",
        "/etc/passwd.mcap",
        "./tiny.mcap",
        "..\\tiny.mcap",
        "C:/tiny.mcap",
        "~/tiny.mcap",
        ".cache/tiny.mcap",
        "tiny.mcap\x00.png",
        "tiny.txt",
        "",
    ],
)
def test_hostile_ids_are_refused(tmp_path: Path, bad: str) -> None:
    (tmp_path / "tiny.mcap").write_bytes(b"x")
    with pytest.raises(PathRefused):
        resolve_id(tmp_path, bad, ".mcap", "recording")


def test_symlinks_out_of_the_root_are_refused_and_not_listed(tmp_path: Path) -> None:
    root, outside = tmp_path / "data", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (outside / "secret.mcap").write_bytes(b"x")
    (root / "inside.mcap").write_bytes(b"x")
    (root / "link.mcap").symlink_to(outside / "secret.mcap")
    (root / "linkdir").symlink_to(outside, target_is_directory=True)
    (root / "ok.mcap").symlink_to(root / "inside.mcap")  # a link that stays inside is fine
    with pytest.raises(PathRefused, match="leaves"):
        resolve_id(root, "link.mcap", ".mcap", "recording")
    with pytest.raises(PathRefused, match="leaves"):
        resolve_id(root, "linkdir/secret.mcap", ".mcap", "recording")
    assert resolve_id(root, "ok.mcap", ".mcap", "recording") == (root / "inside.mcap").resolve()
    assert sorted(list_ids(root, ".mcap")) == ["inside.mcap", "ok.mcap"]
    with pytest.raises(NotListed):
        resolve_id(root, "missing.mcap", ".mcap", "recording")


# ============================================================================================
# Overlays
# ============================================================================================


def fake_maps(h: int = 22, w: int = 40, n: int = 4, peak: tuple[int, int] = (10, 30)) -> FrameMaps:
    p = np.full((h, w), 0.02, np.float32)
    p[peak] = 0.98
    p_n = p / p.sum()
    psi = np.full((h, w), np.radians(90.0), np.float32)
    return FrameMaps(
        p=p,
        p_n=p_n.astype(np.float32),
        sin=np.sin(psi),
        cos=np.cos(psi),
        led=np.stack([np.full((h, w), k / max(1, n - 1), np.float32) for k in range(n)]),
        uv=np.array([(peak[1] + 0.5) * 4, (peak[0] + 0.5) * 4]),
        psi=float(np.radians(90.0)),
        led_prob=np.linspace(0, 1, n),
        stride=(4, 4),
        input_size=(160, 90),
    )


def test_arrow_convention_front_points_down_and_left_side_points_left() -> None:
    assert np.allclose(arrow_direction(0.0), (0.0, 1.0))
    assert np.allclose(arrow_direction(np.pi / 2), (-1.0, 0.0))
    assert np.allclose(arrow_direction(np.pi), (0.0, -1.0), atol=1e-12)


def test_each_overlay_changes_the_picture_and_the_map_lands_on_its_cell() -> None:
    rgb = np.full((360, 640, 3), 128, np.uint8)
    maps = fake_maps()
    names = ("bf", "bb", "tl", "tr")
    base = render_view(rgb, maps, None, ViewOptions(frozenset(), 0.6), names)
    assert np.array_equal(base[..., ::-1], rgb)  # no layer: the frame as it was (BGR)
    pictures = {}
    for layer in ("p", "psi", "led", "pred"):
        pictures[layer] = render_view(rgb, maps, None, ViewOptions(frozenset({layer}), 0.6), names)
        assert not np.array_equal(pictures[layer], base), layer
    # The P peak cell (10, 30) at stride 4 on a 160-px input is 16x16 px of the 640-px frame.
    heat = pictures["p"].astype(int)
    assert heat[10 * 16 + 8, 30 * 16 + 8].sum() > heat[2 * 16 + 8, 5 * 16 + 8].sum()
    # The hue layer is masked by P: strong at the peak, nearly absent elsewhere.
    hue = pictures["psi"].astype(int)
    assert np.abs(hue[10 * 16 + 8, 30 * 16 + 8] - 128).sum() > 100
    assert np.abs(hue[4 * 16 + 8, 12 * 16 + 8] - 128).sum() < 30
    # Two LED channels give two pictures; opacity 0 leaves the frame untouched under the map.
    one = render_view(rgb, maps, None, ViewOptions(frozenset({"led"}), 0.6, led=1), names)
    assert not np.array_equal(one, pictures["led"])
    clear = render_view(rgb, maps, None, ViewOptions(frozenset({"p"}), 0.0), names)
    assert np.array_equal(clear[100:200, 200:400], base[100:200, 200:400])


def test_output_width_scales_small_recordings() -> None:
    rgb = np.zeros((90, 160, 3), np.uint8)
    out = render_view(
        rgb, fake_maps(), None, ViewOptions(frozenset({"p", "pred"}), 0.5, 0, 640), ("a",) * 4
    )
    assert out.shape == (360, 640, 3)


# ============================================================================================
# Map cache
# ============================================================================================


def test_map_cache_round_trips_and_stays_within_its_bound(tmp_path: Path) -> None:
    maps = fake_maps()
    size = len(maps.to_bytes())
    cache = MapCache(tmp_path / "maps", max_bytes=int(size * 3.5), memory_items=2)
    for row in range(6):
        cache.put(f"ck-rec/{row}", maps)
    files = sorted(p.name for p in (tmp_path / "maps" / "ck-rec").glob("*.npz"))
    assert files == ["3.npz", "4.npz", "5.npz"]  # the least recently used went first
    assert cache.stats().bytes <= cache.max_bytes
    again = MapCache(tmp_path / "maps", max_bytes=int(size * 3.5), memory_items=2)
    got = again.get("ck-rec/4")  # a new process finds it on disk
    assert got is not None and np.allclose(got.p, maps.p, atol=1e-3)
    assert got.stride == (4, 4) and got.input_size == (160, 90)
    assert again.get("ck-rec/0") is None
    # A use refreshes: 4 and then 3 were used, so a new entry evicts 5 (now the oldest).
    again.get("ck-rec/3")
    again.put("ck-rec/9", maps)
    left = sorted(p.name for p in (tmp_path / "maps" / "ck-rec").glob("*.npz"))
    assert left == ["3.npz", "4.npz", "9.npz"]


# ============================================================================================
# Sample tables
# ============================================================================================


def sample_frame(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    visible = rng.random(n) < 0.6
    e_uv = np.where(visible, rng.gamma(2.0, 10.0, n), np.nan)
    table = pd.DataFrame(
        {
            "recording": np.where(rng.random(n) < 0.5, "a/one.mcap", "two.mcap"),
            "row": np.arange(n),
            "t_ns": 1_000_000_000 + np.arange(n) * 333_333_333,
            "camera": "RM1",
            "peer": "RM2",
            "visible": visible,
            "depth": rng.uniform(0.5, 4.0, n),
            "psi_true": rng.uniform(-np.pi, np.pi, n),
            "E_uv": e_uv,
            "E_psi": np.where(visible, rng.uniform(0, 180, n), np.nan),
        }
    )
    for name in ("bf", "bb"):
        table[f"led_{name}_prob"] = rng.random(n)
        table[f"led_{name}_true"] = (rng.random(n) < 0.5).astype(float)
        table[f"led_{name}_known"] = rng.random(n) < 0.9
        table[f"facing_{name}"] = rng.random(n) < 0.5
    return table


def test_sample_table_sorts_filters_and_pages() -> None:
    table = SampleTable(sample_frame(2000))
    page = table.page("E_uv", descending=True, limit=100, visible_only=True)
    values = table.columns["E_uv"][page.indices]
    assert page.total == int(table.visible.sum())
    assert np.all(np.diff(values) <= 0) and np.isfinite(values).all()
    # NaN sorts last both ways: ascending over all rows ends with the invisible ones.
    everything = table.page("E_uv", limit=2000)
    assert np.isnan(table.columns["E_uv"][everything.indices[-1]])
    ranged = table.page("row", ranges={"E_uv": (10.0, 20.0), "depth": (None, 2.0)}, limit=2000)
    assert ranged.total > 0
    assert np.all(
        (table.columns["E_uv"][ranged.indices] >= 10)
        & (table.columns["depth"][ranged.indices] <= 2)
    )
    second = table.page("row", offset=50, limit=50)
    assert list(second.indices) == list(range(50, 100))
    only = table.page("row", recording="two.mcap", limit=2000)
    assert set(table.recording[only.indices]) == {"two.mcap"}
    led = table.columns["led_err"]
    assert np.nanmax(led) <= 1 and np.nanmin(led) >= 0


def test_sample_table_is_fast_for_100k_rows() -> None:
    # CPU time of this process, so that other jobs on the machine do not make it flaky.
    table = SampleTable(sample_frame(100_000))
    started = time.process_time()
    page = table.page("E_psi", descending=True, offset=500, limit=50, visible_only=True,
                      ranges={"depth": (1.0, 3.0)})  # fmt: skip
    first = time.process_time() - started
    started = time.process_time()
    table.page("E_psi", descending=True, offset=1000, limit=50, visible_only=True)
    again = time.process_time() - started
    assert len(page.indices) == 50
    assert first < 0.5 and again < 0.05, (first, again)


@pytest.mark.parametrize("text", ["E_uv", "E_uv:1", "nope:1:2", "E_uv:a:", "E_uv:nan:"])
def test_bad_ranges_are_refused_with_the_expected_form(text: str) -> None:
    with pytest.raises(ValueError, match="range"):
        parse_range(text, ("E_uv",))


def test_ranges_parse_open_bounds() -> None:
    assert parse_range("E_uv:10:", ("E_uv",)) == ("E_uv", (10.0, None))
    assert parse_range("E_uv::2.5", ("E_uv",)) == ("E_uv", (None, 2.5))
