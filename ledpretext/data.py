"""Training data: time-block splits over recordings, and frames decoded once into memory.

A split never puts a frame near a frame of another split: recordings are cut into time blocks,
each block goes wholesale to one split, and frames within `guard_s` of a block boundary that
borders another split are dropped (consecutive frames at 3 FPS are near-duplicates).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from ledpretext.errors import ConfigError, RecordingError
from ledpretext.recording import Recording
from ledpretext.robots import RobotDescription

Split = Literal["train", "val", "test"]
SPLITS: tuple[Split, ...] = ("train", "val", "test")


@dataclass
class SplitConfig:
    block_s: float = 60.0  # length of the time blocks that are assigned wholesale to one split [s]
    val_share: float = 0.1  # share of blocks for validation (model selection, no pose labels used)
    test_share: float = 0.1  # share of blocks for the test split (evaluation only)
    guard_s: float = 5.0  # drop frames this close to a boundary with a block of another split [s]
    seed: int = 0  # seed of the block assignment (independent of the training seed)


@dataclass
class DataConfig:
    # Recordings split into train/val/test by time blocks (see SplitConfig).
    recordings: tuple[Path, ...] = ()
    # Recordings used whole for one split. When given, that split takes no blocks from `recordings`.
    train_recordings: tuple[Path, ...] = ()
    val_recordings: tuple[Path, ...] = ()
    test_recordings: tuple[Path, ...] = ()
    split: SplitConfig = field(default_factory=SplitConfig)
    # Train the Upperbound on frames with the peer in the image only (a motion-capture filter; a
    # Pretext run refuses it: it uses no pose label). False = every frame, as the paper.
    only_visible: bool = False
    # Pretext batches are pairs: each frame with the frame of the same camera within this many
    # seconds whose LED labels differ most (`contrast_partners`); None = three LED periods as the
    # labels show them; 0 = frames drawn one by one.
    pair_window_s: float | None = None
    # Black out the camera robot's own barrel, as the reference code does (rows 280-360, cols
    # 270-370 at 640x360), as fractions of the image (x0, y0, x1, y1); None keeps the image whole.
    self_mask: tuple[float, float, float, float] | None = (270 / 640, 280 / 360, 370 / 640, 1.0)
    # A file of frames to leave out of the train and val splits (one "recording_name,row" per
    # line, as `ledpretext audit-export` writes it; docs/audits.md). Test frames are never left out.
    exclude: Path | None = None

    def all_recordings(self) -> tuple[Path, ...]:
        return tuple(
            dict.fromkeys(
                [
                    *self.recordings,
                    *self.train_recordings,
                    *self.val_recordings,
                    *self.test_recordings,
                ]
            )
        )

    def validate(self) -> None:
        if not self.all_recordings():
            raise ConfigError("give at least one recording", field="data.recordings")
        s = self.split
        if s.block_s <= 0:
            raise ConfigError(f"must be > 0, got {s.block_s}", field="data.split.block_s")
        if s.guard_s < 0:
            raise ConfigError(f"must be >= 0, got {s.guard_s}", field="data.split.guard_s")
        for name in ("val_share", "test_share"):
            value = getattr(s, name)
            if not 0 <= value < 1:
                raise ConfigError(f"must be in [0, 1), got {value}", field=f"data.split.{name}")
        if s.val_share + s.test_share >= 1:
            raise ConfigError("val_share + test_share must be < 1", field="data.split")
        if self.pair_window_s is not None and self.pair_window_s < 0:
            raise ConfigError(
                f"must be >= 0 (or none), got {self.pair_window_s}", field="data.pair_window_s"
            )
        for path in self.all_recordings():
            if not Path(path).is_file():
                raise ConfigError(f"no such recording: {path}", field="data.recordings")


def assign_blocks(
    t_ns: np.ndarray, split: SplitConfig, allowed: Sequence[Split] = SPLITS
) -> np.ndarray:
    """Split name per frame ("" for guard frames that are dropped), by time blocks."""
    t = (t_ns - t_ns.min()) * 1e-9 if len(t_ns) else np.zeros(0)
    block = np.floor(t / split.block_s).astype(np.int64)
    n_blocks = int(block.max()) + 1 if len(block) else 0
    rng = np.random.default_rng(split.seed)
    shares = {"val": split.val_share, "test": split.test_share}
    labels = np.array(["train"] * n_blocks, dtype=object)
    if set(allowed) != {"train"}:
        order = rng.permutation(n_blocks)
        start = 0
        for name in ("val", "test"):
            if name not in allowed:
                continue
            count = max(1, round(shares[name] * n_blocks)) if shares[name] > 0 else 0
            labels[order[start : start + count]] = name
            start += count
        if "train" not in allowed:
            labels[order[start:]] = allowed[-1]
    out = labels[block] if n_blocks else np.zeros(0, dtype=object)
    # Guard band: drop frames near a boundary with a block of another split.
    if split.guard_s > 0 and n_blocks > 1:
        offset = t - block * split.block_s
        prev_diff = np.zeros(len(t), bool)
        next_diff = np.zeros(len(t), bool)
        has_prev = block > 0
        prev_diff[has_prev] = labels[block[has_prev] - 1] != labels[block[has_prev]]
        has_next = block < n_blocks - 1
        next_diff[has_next] = labels[block[has_next] + 1] != labels[block[has_next]]
        near = (prev_diff & (offset < split.guard_s)) | (
            next_diff & (offset > split.block_s - split.guard_s)
        )
        out = out.copy()
        out[near] = ""
    return out.astype(str)


def split_index(rec: Recording, config: DataConfig) -> pd.DataFrame:
    """The recording's frame index with a `split` column ("" = not used)."""
    index = rec.index.copy()
    path = Path(rec.path)
    dedicated = {
        "train": config.train_recordings,
        "val": config.val_recordings,
        "test": config.test_recordings,
    }
    whole = [name for name, paths in dedicated.items() if any(_same(path, p) for p in paths)]
    if whole:
        index["split"] = whole[0]
        return index
    # Splits with recordings of their own take no blocks from the shared recordings.
    allowed = tuple(s for s in SPLITS if not dedicated[s]) or ("train",)
    index["split"] = assign_blocks(index["t_ns"].to_numpy(), config.split, allowed)
    return index


def _same(a: Path, b: Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def read_exclusions(path: Path | None) -> set[tuple[str, int, str]]:
    """Entries of an exclusion list: (recording file name, row, LED), LED "" for a whole frame.

    Lines are `recording,row` (a whole frame) or `recording,row,led` (`ledpretext.audit.
    exclusions` writes them); the LED column empty means the whole frame, an LED name only that
    LED's label.
    """
    if path is None:
        return set()
    out: set[tuple[str, int, str]] = set()
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ConfigError(
            f"cannot read exclusion list {path}: {exc.strerror or exc}", field="data.exclude"
        ) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"exclusion list {path} is not a text file (UTF-8 lines 'recording,row[,led]')",
            field="data.exclude",
        ) from exc
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#") or line.startswith("recording,"):
            continue
        entry = _exclusion_entry(line)
        if entry is None:
            raise ConfigError(
                f"line {number} of {path} is not 'recording,row' or 'recording,row,led': {line!r}",
                field="data.exclude",
            )
        out.add(entry)
    return out


def _exclusion_entry(line: str) -> tuple[str, int, str] | None:
    name, _, row = line.rpartition(",")
    if name and _is_int(row):
        return Path(name).name, int(row), ""
    parts = line.rsplit(",", 2)
    if len(parts) == 3 and parts[0] and _is_int(parts[1]):
        return Path(parts[0]).name, int(parts[1]), parts[2].strip()
    return None


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class Exclusions:
    """What an exclusion list leaves out of training, per recording file name."""

    frames: dict[str, np.ndarray]  # rows left out whole
    labels: dict[str, dict[str, np.ndarray]]  # LED name -> rows whose label of it is unknown


def load_exclusions(
    recordings: Sequence[Recording], path: Path | None, led_names: Sequence[str] = ()
) -> Exclusions:
    """The exclusion list at `path`, checked against the recordings and their LED names.

    A list that names none of the recordings, rows past a recording's end (an export of another
    recording, or of an older version of it) or an LED the recordings do not have is a mistake
    and raises ConfigError.
    """
    if path is None:
        return Exclusions({}, {})
    listed = read_exclusions(path)
    sizes = {Path(rec.path).name: len(rec.index) for rec in recordings}
    names = sorted({name for name, _, _ in listed})
    if listed and not set(names) & set(sizes):
        raise ConfigError(
            f"exclusion list {path} names {', '.join(names)}, none of the recordings "
            f"({', '.join(sorted(sizes))})",
            field="data.exclude",
        )
    unknown = sorted({led for _, _, led in listed if led and led not in led_names})
    if unknown:
        raise ConfigError(
            f"exclusion list {path} names LED {', '.join(unknown)}; the recordings' LEDs are "
            f"{', '.join(led_names)}",
            field="data.exclude",
        )
    frames: dict[str, np.ndarray] = {}
    labels: dict[str, dict[str, np.ndarray]] = {}
    for name in sizes:
        mine = [(row, led) for n, row, led in listed if n == name]
        rows = np.array(sorted(row for row, _ in mine), np.int64)
        if len(rows) and (rows[0] < 0 or rows[-1] >= sizes[name]):
            bad = rows[0] if rows[0] < 0 else rows[-1]
            raise ConfigError(
                f"exclusion list {path} names row {bad} of {name}, which has rows 0-"
                f"{sizes[name] - 1}",
                field="data.exclude",
            )
        frames[name] = np.array(sorted(row for row, led in mine if not led), np.int64)
        labels[name] = {
            led: np.array(sorted(row for row, k in mine if k == led), np.int64)
            for led in sorted({k for _, k in mine if k})
        }
    return Exclusions(frames, labels)


# Index columns that carry no motion-capture information: where a frame is in the file, when
# it was taken, by which camera of which peer, and the LED states. A Pretext run's frames keep
# only these (`load_frames(pose=False)`), so no pose label can reach its training or selection.
LED_ONLY_COLUMNS: tuple[str, ...] = (
    "row", "t_ns", "frame", "camera", "peer", "jpeg_offset", "jpeg_length", "chunk_offset",
    "chunk_jpeg_offset", "led_age_s", "split", "recording", "image_width", "image_height",
)  # fmt: skip


@dataclass
class FrameSet:
    """Frames of one split decoded at the model's input size, with their labels.

    The pose fields are None for frames loaded without pose labels (`load_frames(pose=False)`).
    """

    images: torch.Tensor  # (N, 3, H, W) uint8 RGB
    leds: torch.Tensor  # (N, n) float 0/1 LED states of the peer
    led_mask: torch.Tensor  # (N, n) bool: LED state known
    u: torch.Tensor | None  # (N,) float, input-image pixels (NaN where not projectable)
    v: torch.Tensor | None
    psi: torch.Tensor | None  # (N,) rad
    visible: torch.Tensor | None  # (N,) bool
    facing: torch.Tensor | None  # (N, n) bool
    table: pd.DataFrame  # the index rows, with `recording` and `split` columns

    def __len__(self) -> int:
        return len(self.images)

    @property
    def has_pose(self) -> bool:
        return self.u is not None

    def network_images(self, idx: torch.Tensor, device: torch.device) -> torch.Tensor:
        """Frames `idx` as the network takes them: float in [0, 1] on `device`, channels_last
        (oneDNN's convolutions run about 1.4x faster on CPU in this layout)."""
        image = self.images[idx].to(device, non_blocking=True).float().div_(255.0)
        return image.contiguous(memory_format=torch.channels_last)


def led_layout(recordings: Sequence[Recording]) -> RobotDescription:
    """The LED layout shared by every robot of every recording (a mismatch is an error)."""
    first: RobotDescription | None = None
    for rec in recordings:
        for robot in rec.robots.values():
            if first is None:
                first = robot
            elif robot.led_names != first.led_names or not np.allclose(
                robot.led_azimuths, first.led_azimuths
            ):
                raise RecordingError(
                    f"LED layout of robot {robot.robot_id} ({', '.join(robot.led_names)}) differs "
                    f"from robot {first.robot_id} ({', '.join(first.led_names)})",
                    rec.path,
                )
    if first is None:
        raise RecordingError("no robot descriptions in the given recordings")
    return first


def jpeg_size(jpeg: bytes) -> tuple[int, int] | None:
    """(W, H) from a JPEG's frame header without decoding it; None when no header is found."""
    if jpeg[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(jpeg)
    while i + 4 <= n:
        if jpeg[i] != 0xFF:
            return None
        marker = jpeg[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        if length < 2:  # a damaged segment: its length counts its own two bytes
            return None
        # SOF0-SOF15 carry the size, except DHT (C4), JPG (C8) and DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            height = int.from_bytes(jpeg[i + 5 : i + 7], "big")
            width = int.from_bytes(jpeg[i + 7 : i + 9], "big")
            return (width, height) if width and height else None
        if marker == 0xDA:  # start of scan: no frame header before it
            return None
        i += 2 + length
    return None


def decode_frame(jpeg: bytes, size: tuple[int, int]) -> np.ndarray:
    """JPEG -> RGB uint8 at `size` (W, H), using libjpeg's DCT scaling when it reduces exactly.

    The frame size comes from the JPEG header, so a reduced decode is the only decode.
    """
    buf = np.frombuffer(jpeg, np.uint8)
    full = jpeg_size(jpeg)
    flag = cv2.IMREAD_COLOR
    if full is not None:
        for reduced, factor in ((cv2.IMREAD_REDUCED_COLOR_4, 4), (cv2.IMREAD_REDUCED_COLOR_2, 2)):
            if full[0] // factor >= size[0] and full[1] // factor >= size[1]:
                flag = reduced
                break
    image = cv2.imdecode(buf, flag)
    if image is None:
        raise RecordingError("a camera frame is not a decodable JPEG")
    if (image.shape[1], image.shape[0]) != size:
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def apply_self_mask(images: np.ndarray, mask: tuple[float, float, float, float] | None) -> None:
    """Black out the camera robot's own body in place (N, H, W, 3)."""
    if mask is None:
        return
    h, w = images.shape[1:3]
    x0, y0, x1, y1 = mask
    images[:, int(round(y0 * h)) : int(round(y1 * h)), int(round(x0 * w)) : int(round(x1 * w))] = 0


def split_rows(
    recordings: Sequence[Recording],
    config: DataConfig,
    split: Split,
    *,
    only_visible: bool | None = None,
    pose: bool = True,
) -> list[tuple[Recording, pd.DataFrame]]:
    """Per recording, the index rows of one split that `load_frames` decodes (nothing decoded);
    with `pose=False` only the `LED_ONLY_COLUMNS` and the LED labels."""
    # Reviewed-bad labels would also steer model selection, so validation leaves them out too;
    # the test split is the measurement and keeps every frame and label.
    names = led_layout(recordings).led_names if config.exclude is not None else ()
    excluded = load_exclusions(recordings, config.exclude if split != "test" else None, names)
    only_visible = config.only_visible if only_visible is None else only_visible
    tables = []
    for rec in recordings:
        table = split_index(rec, config)
        keep = table["split"] == split
        if only_visible:
            keep &= table["visible"]
        name = Path(rec.path).name
        rows = excluded.frames.get(name)
        if rows is not None:
            keep &= ~table["row"].isin(rows)
        part = table[keep].copy()
        for led, masked in excluded.labels.get(name, {}).items():
            # An unknown label (-1) is what the losses already mask.
            part.loc[part["row"].isin(masked), f"led_{led}"] = -1
        part["recording"] = str(rec.path)
        part["image_width"] = part["camera"].map(lambda c, r=rec: r.cameras[c].width)
        part["image_height"] = part["camera"].map(lambda c, r=rec: r.cameras[c].height)
        if not pose:
            part = part[[c for c in part.columns if _led_only(c)]]
        tables.append((rec, part))
    return tables


def _led_only(column: str) -> bool:
    return column in LED_ONLY_COLUMNS or (column.startswith("led_") and column != "led_age_s")


def load_frames(
    recordings: Sequence[Recording],
    config: DataConfig,
    split: Split,
    size: tuple[int, int],
    *,
    only_visible: bool | None = None,
    pose: bool = True,
    progress: bool = True,
) -> FrameSet:
    """Decode the frames of one split from all recordings at `size` (W, H); `pose=False` leaves
    every motion-capture column out (a Pretext run's frames)."""
    if not pose and (config.only_visible if only_visible is None else only_visible):
        raise ConfigError("frames without pose labels cannot be filtered by visibility")
    layout = led_layout(recordings)
    tables = split_rows(recordings, config, split, only_visible=only_visible, pose=pose)
    n = sum(len(part) for _, part in tables)
    width, height = size
    images = np.zeros((n, height, width, 3), np.uint8)
    bar = tqdm(total=n, desc=f"decode {split}", unit="frame", disable=not progress, leave=False)
    i = 0
    for rec, part in tables:
        for row in part["row"].to_numpy():
            images[i] = decode_frame(rec.jpeg(int(row)), size)
            i += 1
            bar.update()
    bar.close()
    apply_self_mask(images, config.self_mask)
    table = pd.concat([part for _, part in tables], ignore_index=True) if tables else pd.DataFrame()
    return frameset_from_table(images, table, layout)


def frameset_from_table(
    images: np.ndarray, table: pd.DataFrame, layout: RobotDescription
) -> FrameSet:
    """Labels scaled to the decoded image size; the index holds them at the camera's size. A
    table without pose columns (`split_rows(pose=False)`) gives a FrameSet without pose fields."""
    n = len(table)
    names = layout.led_names
    leds = np.zeros((0, len(names)), np.float32)
    if n:
        leds = np.stack([table[f"led_{k}"].to_numpy() for k in names], 1).astype(np.float32)
    frames = FrameSet(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(),
        leds=torch.from_numpy(np.clip(leds, 0, 1)),
        led_mask=torch.from_numpy(leds >= 0),
        u=None,
        v=None,
        psi=None,
        visible=None,
        facing=None,
        table=table,
    )
    if "u" not in table.columns:
        return frames
    facing = np.zeros((0, len(names)), bool)
    u = v = psi = np.zeros(0)
    visible = np.zeros(0, bool)
    if n:
        facing = np.stack([table[f"facing_{k}"].to_numpy() for k in names], 1).astype(bool)
        u = table["u"].to_numpy() * images.shape[2] / table["image_width"].to_numpy()
        v = table["v"].to_numpy() * images.shape[1] / table["image_height"].to_numpy()
        psi = table["psi"].to_numpy()
        visible = table["visible"].to_numpy().astype(bool)
    return dataclasses.replace(
        frames,
        u=torch.from_numpy(u.astype(np.float32)),
        v=torch.from_numpy(v.astype(np.float32)),
        psi=torch.from_numpy(psi.astype(np.float32)),
        visible=torch.from_numpy(visible),
        facing=torch.from_numpy(facing),
    )


def led_period_s(table: pd.DataFrame, led_names: Sequence[str]) -> float | None:
    """The median time [s] a frame stream's LED labels stay the same (the LED re-randomization
    period, as the labels show it), over every (recording, camera, peer) stream; None when no
    label changes."""
    runs: list[np.ndarray] = []
    labels = table[[f"led_{k}" for k in led_names]].to_numpy()
    keys = [c for c in ("recording", "camera", "peer") if c in table.columns]
    for _, group in table.groupby(keys, sort=False) if keys else [(None, table)]:
        order = np.argsort(group["t_ns"].to_numpy(), kind="stable")
        t = group["t_ns"].to_numpy()[order] * 1e-9
        lab = labels[table.index.get_indexer(group.index)][order]
        change = np.flatnonzero((lab[1:] != lab[:-1]).any(axis=1)) + 1
        if len(change) > 1:
            runs.append(np.diff(t[change]))
    if not runs:
        return None
    return float(np.median(np.concatenate(runs)))


def contrast_partners(table: pd.DataFrame, led_names: Sequence[str], window_s: float) -> np.ndarray:
    """(N,) for each row of `table`, the row of the same camera and peer within `window_s`
    seconds whose known LED labels differ from its own in the most LEDs (the nearest in time
    among equals); -1 where no frame in the window differs in any LED.

    Two frames a few seconds apart show nearly the same scene: in a batch of such pairs, what
    an LED map would learn from the background cancels between the two frames, and the LED is
    what changed (`losses.contrastive_mil`). Uses timestamps and LED labels only.
    """
    n = len(table)
    partner = np.full(n, -1, dtype=np.int64)
    if n == 0 or window_s <= 0:
        return partner
    labels = table[[f"led_{k}" for k in led_names]].to_numpy()
    keys = [c for c in ("recording", "camera", "peer") if c in table.columns]
    positions = np.arange(n)
    for _, group in table.groupby(keys, sort=False) if keys else [(None, table)]:
        rows = positions[table.index.get_indexer(group.index)]
        rows = rows[np.argsort(table["t_ns"].to_numpy()[rows], kind="stable")]
        t = table["t_ns"].to_numpy()[rows] * 1e-9
        lab = labels[rows]
        best_diff = np.zeros(len(rows), dtype=np.int64)
        best_gap = np.full(len(rows), np.inf)
        best = np.full(len(rows), -1, dtype=np.int64)
        offset = 1
        while offset < len(rows):
            ahead = t[offset:] - t[:-offset]  # gap from row i to row i + offset
            if not (ahead <= window_s).any():
                break
            for i, j, gap in (
                (np.arange(len(rows) - offset), np.arange(offset, len(rows)), ahead),
                (np.arange(offset, len(rows)), np.arange(len(rows) - offset), ahead),
            ):
                known = (lab[i] >= 0) & (lab[j] >= 0)
                diff = ((lab[i] != lab[j]) & known).sum(axis=1)
                better = (gap <= window_s) & (
                    (diff > best_diff[i]) | ((diff == best_diff[i]) & (gap < best_gap[i]))
                )
                better &= diff > 0
                best_diff[i[better]] = diff[better]
                best_gap[i[better]] = gap[better]
                best[i[better]] = j[better]
            offset += 1
        found = best >= 0
        partner[rows[found]] = rows[best[found]]
    return partner
