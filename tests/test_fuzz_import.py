"""Fuzzing the importers' inputs (issue 32): mutated and garbage topic maps and HDF5 files give
a result or one of the project's own errors (LedpretextError), never another exception, and a
failed HDF5 import leaves no output behind. Bounded: a few hundred examples, a few seconds."""

from __future__ import annotations

import contextlib
import tomllib
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_import_h5 import write_authors_h5

from ledpretext.errors import LedpretextError
from ledpretext.io import h5 as h5_module
from ledpretext.io.h5 import H5ImportConfig, import_h5
from ledpretext.io.ros2 import TopicMap, load_topic_map, parse_topic_map

EXAMPLE_MAP = Path(__file__).parents[1] / "docs" / "examples" / "robomaster_topics.toml"
BASE_MAP = tomllib.loads(EXAMPLE_MAP.read_text())
# Derandomized: the same examples every run, so the suite never fails by the draw (a wider
# random search is `--hypothesis-seed=random` with these tests' settings changed locally).
FUZZ = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

# Values a TOML file (or a Python caller) can put anywhere in a map.
scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(["header", "log", "robomaster_s1", "/tf", "data", "bf", "_", "RM1", "a/b"])
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=10,
)


def mutate(data: Any, draw: Any, depth: int = 0) -> Any:
    """`data` with one node somewhere below it replaced, removed or added."""
    if not isinstance(data, dict | list) or not data or depth > 4:
        return draw(values)
    if isinstance(data, list):
        k = draw(st.integers(0, len(data) - 1))
        return [mutate(x, draw, depth + 1) if i == k else x for i, x in enumerate(data)]
    out = dict(data)
    key = draw(st.sampled_from(sorted(out)))
    action = draw(st.sampled_from(["descend", "replace", "delete", "add"]))
    if action == "descend":
        out[key] = mutate(out[key], draw, depth + 1)
    elif action == "replace":
        out[key] = draw(values)
    elif action == "delete":
        del out[key]
    else:
        out[draw(st.text(max_size=8))] = draw(values)
    return out


@FUZZ
@given(st.data())
def test_mutated_topic_maps_give_a_map_or_a_source_error(tmp_path: Path, data: st.DataObject):
    mapping = BASE_MAP
    for _ in range(data.draw(st.integers(1, 3))):
        mapping = mutate(mapping, data.draw)
    try:
        result = parse_topic_map(mapping, tmp_path / "map.toml")
    except LedpretextError:
        return
    assert isinstance(result, TopicMap) and len(result.robots) >= 2


@FUZZ
@given(
    st.binary(max_size=400)
    | st.builds(
        lambda text, at, junk: text[:at] + junk + text[at:],
        st.just(EXAMPLE_MAP.read_bytes()),
        st.integers(0, len(EXAMPLE_MAP.read_bytes())),
        st.binary(min_size=1, max_size=8),
    )
)
def test_garbage_topic_map_files_give_a_map_or_a_source_error(tmp_path: Path, content: bytes):
    path = tmp_path / "map.toml"
    path.write_bytes(content)
    with contextlib.suppress(LedpretextError):
        load_topic_map(path)


# --- HDF5 ---


@pytest.fixture(autouse=True)
def no_metadata_child(monkeypatch: pytest.MonkeyPatch) -> None:
    """The metadata walk in a child process (0.4 s each; tested in test_hardening_import) is left
    out here: hundreds of examples probe the import's own errors."""
    monkeypatch.setattr(h5_module, "check_metadata_returns", lambda source, timeout_s=None: None)


@pytest.fixture(scope="module")
def authors_data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    """A valid file's datasets by key, with images shrunk to 16x9 to keep each import fast."""
    data = write_authors_h5(tmp_path_factory.mktemp("h5") / "base.h5", n=6)
    data["image"] = np.ascontiguousarray(data["image"][:, ::40, ::40])
    return data


def filled(dtype: str, shape: tuple[int, ...], fill: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):  # NaN or 1e30 as an integer: any value will do
        return np.full(shape, fill).astype(dtype)


arrays = st.builds(
    filled,
    st.sampled_from(["f8", "f4", "i8", "u1", "bool", "S4"]),
    st.lists(st.integers(0, 7), min_size=0, max_size=4).map(tuple),
    st.sampled_from([0, 1, 2, -1, 0.5, np.nan, np.inf, 1e30, 2**62]),
)
# h5py stores a list of all-str or all-bytes ids (not a mix) or a number as the attribute
rid_values = (
    st.lists(st.sampled_from(["RM2", "RM6", "RM", "RMx", "RM-1", "RM٣", "RM2 "]), max_size=4)
    | st.lists(st.sampled_from([b"RM2", b"RM6", b"RM\xff", b"\xff\xfe"]), max_size=4)
    | st.integers(-(2**63), 2**63 - 1)
)


def write_mutated(path: Path, data: dict[str, np.ndarray], edits: list[tuple]) -> None:
    """The file of `data` with each (action, key, value) edit applied."""
    datasets: dict[str, Any] = dict(data)
    rids: Any = ["RM2", "RM6"]
    for action, key, value in edits:
        if key == "RIDs":
            rids = None if action == "delete" else value
        elif action == "delete":
            datasets.pop(key, None)
        elif action == "group":
            datasets[key] = "group"
        elif action == "nan" and isinstance(datasets.get(key), np.ndarray):
            values = np.array(datasets[key], dtype=np.float64)
            if values.size:
                values.reshape(-1)[0] = np.nan
            datasets[key] = values
        elif action == "replace":
            datasets[key] = value
    with h5py.File(path, "w") as f:
        if rids is not None:
            f.attrs["RIDs"] = rids
        for key, value in datasets.items():
            if isinstance(value, str):
                f.create_group(key)
            else:
                f.create_dataset(key, data=value)


@FUZZ
@given(st.data())
def test_mutated_hdf5_files_import_or_give_a_source_error(
    authors_data: dict[str, np.ndarray], tmp_path: Path, data: st.DataObject
):
    keys = [*sorted(authors_data), "RIDs"]
    edit = st.tuples(
        st.sampled_from(["delete", "group", "nan", "replace"]), st.sampled_from(keys), arrays
    )
    edits = [
        (action, key, data.draw(rid_values) if key == "RIDs" else value)
        for action, key, value in data.draw(st.lists(edit, min_size=1, max_size=3))
    ]
    source, out = tmp_path / "fuzz.h5", tmp_path / "fuzz.mcap"
    out.unlink(missing_ok=True)
    write_mutated(source, authors_data, edits)
    try:
        import_h5(source, out, H5ImportConfig(progress=False, batch=4))
    except LedpretextError:
        assert not out.exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")]


@FUZZ
@given(st.data())
def test_corrupted_hdf5_bytes_import_or_give_a_source_error(
    authors_data: dict[str, np.ndarray], tmp_path: Path, data: st.DataObject
):
    source, out = tmp_path / "bytes.h5", tmp_path / "bytes.mcap"
    out.unlink(missing_ok=True)
    write_mutated(source, authors_data, [])
    content = bytearray(source.read_bytes())
    for _ in range(data.draw(st.integers(1, 8))):
        at = data.draw(st.integers(0, len(content) - 1))
        content[at] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        content = content[: data.draw(st.integers(0, len(content)))]
    source.write_bytes(bytes(content))
    try:
        import_h5(source, out, H5ImportConfig(progress=False, batch=4))
    except LedpretextError:
        assert not out.exists()
