"""One way from a checkpoint to readouts: `Predictor`, over interchangeable inference backends.

The dashboard, the audits, the Rerun export, `ledpretext eval` and training's validation all read
the network through it, so preprocessing (decode at the network's size, self mask) and readouts
(`ledpretext.readout`) are written once.

Backends run the same network and differ only in speed:

- `torch`: eager PyTorch, the reference.
- `compiled`: `torch.compile` with freezing (Inductor; needs a C++ compiler, compiles once per
  process in tens of seconds).
- `onnxruntime`: the graph exported to ONNX once and cached beside the checkpoint (keyed by its
  hash), run by ONNX Runtime (the `fast` extra).

`auto` takes the first available backend, in the order of their speed that
`benchmarks/bench_inference.py` measures (onnxruntime, compiled, torch), whose output passes a
self-check against `torch` on a fixed batch at load (the same argmax cells, headings within
`HEADING_TOLERANCE_DEG`); a backend that disagrees or fails to build is never used, and
`Predictor.describe()` says why.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import threading
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ledpretext import readout
from ledpretext.checkpoint import Checkpoint, load_checkpoint
from ledpretext.configio import from_dict
from ledpretext.data import DataConfig, FrameSet, apply_self_mask, decode_frame, jpeg_size
from ledpretext.errors import CheckpointError, ConfigError
from ledpretext.model import OUTPUT_KEYS, LedFCN, ModelConfig, ModelOutput, build_model

Backend = Literal["auto", "torch", "compiled", "onnxruntime"]
BACKENDS: tuple[str, ...] = ("auto", "torch", "compiled", "onnxruntime")
# A backend whose headings differ from eager's by more than this on the self-check is not used.
HEADING_TOLERANCE_DEG = 0.5
ONNX_OPSET = 17

# One frame: an RGB uint8 array (H, W, 3) at the recording's size, or the camera's JPEG bytes.
Frames = np.ndarray | Sequence[np.ndarray] | Sequence[bytes]


def resolve_device(name: str | torch.device) -> torch.device:
    """ "auto" = cuda if available, else the CPU; otherwise torch's own device name."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"not a torch device: {name!r}", field="device") from exc


def load_model(ckpt: Checkpoint, device: torch.device | str = "cpu") -> LedFCN:
    """Rebuild the network a checkpoint was trained with, its weights loaded, in eval mode."""
    try:
        model_cfg = from_dict(ModelConfig, ckpt.config["model"], prefix="model.")
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint config has no usable model section: {exc}", ckpt.path
        ) from exc
    model = build_model(model_cfg, n_leds=len(ckpt.robot.leds))
    try:
        model.load_state_dict(ckpt.state_dict)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0:2]
        raise CheckpointError(
            f"weights do not fit architecture {model_cfg.builder!r}: {' '.join(first)}", ckpt.path
        ) from exc
    return model.to(device).eval()


def checkpoint_self_mask(ckpt: Checkpoint) -> tuple[float, float, float, float] | None:
    """The self mask the checkpoint was trained with (DataConfig's default when it names none)."""
    data = ckpt.config.get("data", {})
    mask = data["self_mask"] if "self_mask" in data else DataConfig().self_mask
    return None if mask is None else tuple(float(x) for x in mask)  # type: ignore[return-value]


@dataclass(frozen=True)
class FrameMaps:
    """One frame's maps on the network's output grid (h, w) and its readouts.

    `uv` is in the network's input pixels (the maps' frame); `Prediction` carries positions in
    the recording's pixels.
    """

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
        """A compact serialization (maps as float16) for caches; `from_bytes` reads it."""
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


MAP_KEYS = ("p", "p_n", "sin", "cos", "led")


@dataclass(frozen=True)
class Prediction:
    """Readouts of N frames; positions in the recording's pixels."""

    uv: np.ndarray  # (N, 2) position (u, v) [recording px] (with `flip`, the test-time flip's)
    psi: np.ndarray  # (N,) viewing heading [rad]
    led_prob: np.ndarray  # (N, n) LED-on probabilities
    presence: np.ndarray  # (N,) "peer in view" score in [0, 1] (`readout.presence`)
    uv_plain: np.ndarray  # (N, 2) position of the plain pass [recording px] (= uv without flip)
    p_peak: np.ndarray  # (N,) P_n's mass in the 3x3 cells around its argmax (plain pass)
    p_max_logit: np.ndarray  # (N,) the largest logit of P (plain pass)

    def __len__(self) -> int:
        return len(self.psi)


# --- backends: (B, 3, H, W) float tensor -> the ModelOutput fields, in OUTPUT_KEYS order ---

Forward = Callable[[torch.Tensor], tuple[torch.Tensor, ...]]


class _Fields(torch.nn.Module):
    """The network with a tuple output, which tracers and exporters take."""

    def __init__(self, model: LedFCN) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(image)
        return tuple(getattr(out, k) for k in OUTPUT_KEYS)


def _torch_backend(model: LedFCN, cache: Path | None, threads: int) -> Forward:
    fields = _Fields(model).eval()
    return lambda image: fields(image)


# Each (network, batch size) is a compiled graph of the one `_Fields.forward`; past dynamo's
# default of 8 it would silently run eager (a dashboard with three checkpoints gets there).
COMPILED_GRAPHS = 64


def _compiled_backend(model: LedFCN, cache: Path | None, threads: int) -> Forward:
    import torch._dynamo.config as dynamo_config

    dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, COMPILED_GRAPHS)
    # Freezing folds BatchNorm into the convolutions and prepacks weights for oneDNN.
    compiled = torch.compile(_Fields(model).eval(), options={"freezing": True})
    return lambda image: compiled(image.contiguous(memory_format=torch.channels_last))


def _onnx_backend(model: LedFCN, cache: Path | None, threads: int) -> Forward:
    import onnxruntime as ort

    graph = _onnx_graph(model, cache)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning threads would take the cores the dashboard's other requests need.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])

    def forward(image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        array = image.detach().cpu().contiguous().numpy()
        return tuple(torch.from_numpy(x) for x in session.run(None, {"image": array}))

    return forward


def _onnx_graph(model: LedFCN, cache: Path | None) -> bytes:
    """The network as an ONNX graph with a dynamic batch axis: read from `cache` when it is there,
    else exported (and written to `cache` when that folder takes it)."""
    if cache is not None and cache.is_file():
        return cache.read_bytes()
    width, height = model.input_size
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            _Fields(model).eval().cpu(),
            (torch.zeros(1, 3, height, width),),
            buf,
            dynamo=False,  # the torch.export-based exporter needs onnxscript
            input_names=["image"],
            output_names=list(OUTPUT_KEYS),
            dynamic_axes={"image": {0: "batch"}} | {k: {0: "batch"} for k in OUTPUT_KEYS},
            opset_version=ONNX_OPSET,
        )
    graph = buf.getvalue()
    if cache is not None:
        _write_cache(cache, graph)
    return graph


def _write_cache(cache: Path, graph: bytes) -> None:
    """Write the exported graph atomically and drop the graphs of earlier versions of the same
    checkpoint; a folder that does not take it (read-only, full) only costs a re-export."""
    tmp = cache.with_name(cache.name + ".tmp")
    try:
        tmp.write_bytes(graph)
        tmp.replace(cache)
    except OSError:
        tmp.unlink(missing_ok=True)
        return
    stem = cache.name.split(".")[0]
    for old in cache.parent.glob(f"{stem}.*.onnx"):
        if old != cache and old.name.count(".") == cache.name.count("."):
            old.unlink(missing_ok=True)


_BUILDERS: dict[str, Callable[[LedFCN, Path | None, int], Forward]] = {
    "torch": _torch_backend,
    "compiled": _compiled_backend,
    "onnxruntime": _onnx_backend,
}


def available_backends() -> list[str]:
    """The concrete backends this installation can run, fastest expected first."""
    names = []
    if importlib.util.find_spec("onnxruntime") and importlib.util.find_spec("onnx"):
        names.append("onnxruntime")
    names.append("compiled")
    names.append("torch")
    return names


@dataclass(frozen=True)
class BackendCheck:
    """What the self-check at load found for one backend."""

    name: str
    agrees: bool
    note: str


class Predictor:
    """A network, its preprocessing and readouts; `from_checkpoint` for a saved model.

    `maps(frames)` gives each frame's maps at the network's grid, `predict(frames)` the readouts
    in the recording's pixels. Frames are RGB uint8 arrays at the recording's size, (N, H, W, 3)
    or a sequence of (H, W, 3), or JPEG bytes (decoded straight at the network's size, as
    training decodes them). One forward runs at a time per predictor: CPU threads are few.
    """

    def __init__(
        self,
        model: LedFCN,
        *,
        self_mask: tuple[float, float, float, float] | None = None,
        backend: Backend = "torch",
        device: str | torch.device = "cpu",
        checkpoint: Checkpoint | None = None,
        threads: int | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise ConfigError(f"unknown backend {backend!r}; one of {BACKENDS}", field="backend")
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.self_mask = self_mask
        self.checkpoint = checkpoint
        self.threads = threads or torch.get_num_threads()
        self.lock = threading.Lock()
        self.checks: list[BackendCheck] = []
        self.backend, self._forward = self._choose(backend)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        backend: Backend = "auto",
        device: str | torch.device = "cpu",
        threads: int | None = None,
    ) -> Predictor:
        """Load a .safetensors checkpoint (CheckpointError with one line when it is not one)."""
        return cls.from_loaded(load_checkpoint(Path(path)), backend, device, threads)

    @classmethod
    def from_loaded(
        cls,
        ckpt: Checkpoint,
        backend: Backend = "auto",
        device: str | torch.device = "cpu",
        threads: int | None = None,
    ) -> Predictor:
        """A Predictor for a checkpoint already read (`checkpoint.load_checkpoint`)."""
        return cls(
            load_model(ckpt, "cpu"),
            self_mask=checkpoint_self_mask(ckpt),
            backend=backend,
            device=device,
            checkpoint=ckpt,
            threads=threads,
        )

    # --- properties ---

    @property
    def input_size(self) -> tuple[int, int]:
        """(W, H) the network takes."""
        return tuple(self.model.input_size)  # type: ignore[return-value]

    @property
    def stride(self) -> tuple[int, int]:
        """(sy, sx) input pixels per output cell."""
        return readout.stride_pair(self.model.stride)

    @property
    def led_names(self) -> tuple[str, ...]:
        if self.checkpoint is None:
            return tuple(f"led{k}" for k in range(self.model.n_leds))
        return self.checkpoint.robot.led_names

    @property
    def path(self) -> Path | None:
        return None if self.checkpoint is None else Path(self.checkpoint.path)

    # --- inputs ---

    def network_input(self, frames: Frames) -> tuple[torch.Tensor, np.ndarray]:
        """(B, 3, H, W) float in [0, 1] on the device, masked as in training, and each frame's
        (W, H) at the recording's size (B, 2)."""
        images, sizes = self._network_images(frames)
        apply_self_mask(images, self.self_mask)
        tensor = torch.from_numpy(images).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        return tensor, sizes

    def _network_images(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        size = self.input_size
        if isinstance(frames, np.ndarray) and frames.ndim == 4:
            frames = list(frames)
        images, sizes = [], []
        for frame in frames:
            if isinstance(frame, bytes | bytearray | memoryview):
                jpeg = bytes(frame)
                images.append(decode_frame(jpeg, size))
                sizes.append(jpeg_size(jpeg) or size)
                continue
            array = np.asarray(frame)
            if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
                raise ConfigError(
                    f"a frame must be RGB uint8 (H, W, 3) or JPEG bytes, got {array.dtype} "
                    f"{array.shape}",
                    field="frames",
                )
            sizes.append((array.shape[1], array.shape[0]))
            same = (array.shape[1], array.shape[0]) == size
            images.append(
                array.copy() if same else cv2.resize(array, size, interpolation=cv2.INTER_AREA)
            )
        if not images:
            w, h = size
            return np.zeros((0, h, w, 3), np.uint8), np.zeros((0, 2))
        return np.stack(images), np.asarray(sizes, np.float64)

    # --- the forward and the readouts ---

    @torch.no_grad()
    def forward(self, image: torch.Tensor) -> ModelOutput:
        """The network's maps for a (B, 3, H, W) batch of network inputs, by this backend."""
        with self.lock:
            fields = self._forward(image)
        return ModelOutput(
            **{k: v.to(self.device) for k, v in zip(OUTPUT_KEYS, fields, strict=True)}
        )

    @torch.no_grad()
    def read(
        self,
        image: torch.Tensor,
        *,
        refine: bool = False,
        flip_mirror: np.ndarray | None = None,
    ) -> dict[str, torch.Tensor]:
        """Readouts of a batch of network inputs, in network input pixels: uv (B, 2), psi (B,),
        led_prob (B, n), presence (B,), and from the plain pass uv_plain, p_peak, p_max_logit.

        `flip_mirror` (the LED mirror permutation, `augment.mirror_permutation_for`) turns on the
        test-time flip: each frame is also read mirrored and the two readouts averaged
        (`readout.flip_average`).
        """
        read = readout.Readout(self.model.stride, refine=refine)
        out = self.forward(image)
        plain = read(out)
        extra = {
            "uv_plain": plain.uv,
            "p_peak": peak_mass(plain.p_n),
            "p_max_logit": out.p_logit.flatten(1).max(dim=1).values,
        }
        result = plain
        if flip_mirror is not None:
            mirrored = read(self.forward(image.flip(-1)))
            mirror = torch.as_tensor(flip_mirror, device=image.device)
            result = readout.flip_average(plain, mirrored, float(image.shape[-1]), mirror)
        return {
            "uv": result.uv,
            "psi": result.psi,
            "led_prob": result.led_prob,
            "presence": result.presence,
        } | extra

    def predict(
        self,
        frames: Frames,
        *,
        batch_size: int = 64,
        refine: bool = False,
        flip_mirror: np.ndarray | None = None,
    ) -> Prediction:
        """Readouts of frames in the recording's pixels (see `read` for the options)."""
        parts: list[dict[str, np.ndarray]] = []
        items = list(frames) if not isinstance(frames, np.ndarray) else frames
        for start in range(0, len(items), batch_size):
            image, sizes = self.network_input(items[start : start + batch_size])
            got = self.read(image, refine=refine, flip_mirror=flip_mirror)
            scale = sizes / np.array(self.input_size, np.float64)
            part = {k: v.cpu().numpy().astype(np.float64) for k, v in got.items()}
            part["uv"] = part["uv"] * scale
            part["uv_plain"] = part["uv_plain"] * scale
            parts.append(part)
        if not parts:
            n = self.model.n_leds
            empty = np.zeros(0)
            return Prediction(np.zeros((0, 2)), empty, np.zeros((0, n)), empty,
                              np.zeros((0, 2)), empty, empty)  # fmt: skip
        joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return Prediction(**joined)

    def predict_frameset(
        self,
        frames: FrameSet,
        *,
        batch_size: int = 64,
        refine: bool = False,
        flip_mirror: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Readouts of frames already decoded at the network's size (training's and evaluation's
        `FrameSet`), in network input pixels: u, v, psi, leds (N, n), presence."""
        keys = ("u", "v", "psi", "leds", "presence")
        outputs: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        for start in range(0, len(frames), batch_size):
            idx = torch.arange(start, min(start + batch_size, len(frames)))
            got = self.read(
                frames.network_images(idx, self.device), refine=refine, flip_mirror=flip_mirror
            )
            outputs["u"].append(got["uv"][:, 0].cpu().numpy())
            outputs["v"].append(got["uv"][:, 1].cpu().numpy())
            outputs["psi"].append(got["psi"].cpu().numpy())
            outputs["leds"].append(got["led_prob"].cpu().numpy())
            outputs["presence"].append(got["presence"].cpu().numpy())
        if not len(frames):
            n = frames.leds.shape[1]
            return {k: np.zeros(0) for k in keys} | {"leds": np.zeros((0, n))}
        return {k: np.concatenate(v) for k, v in outputs.items()}

    @torch.no_grad()
    def maps(self, frames: Frames) -> list[FrameMaps]:
        """Each frame's maps at the network's grid and its readouts (network input pixels)."""
        image, _ = self.network_input(frames)
        out = self.forward(image)
        p_n = readout.normalize_p(out.p_logit)
        uv = readout.position(out.p_logit, self.model.stride).cpu().numpy()
        psi = readout.heading(p_n, out.sin, out.cos).cpu().numpy()
        led_prob = readout.led_probabilities(p_n, out.led).cpu().numpy()
        arrays = {
            "p": out.p.cpu().numpy(),
            "p_n": p_n.cpu().numpy(),
            "sin": out.sin.cpu().numpy(),
            "cos": out.cos.cpu().numpy(),
            "led": out.led.cpu().numpy(),
        }
        return [
            FrameMaps(
                **{k: v[i].astype(np.float32) for k, v in arrays.items()},
                uv=uv[i].astype(np.float64),
                psi=float(psi[i]),
                led_prob=led_prob[i].astype(np.float64),
                stride=self.stride,
                input_size=self.input_size,
            )
            for i in range(len(image))
        ]

    # --- choosing a backend ---

    @torch.no_grad()
    def _choose(self, backend: str) -> tuple[str, Forward]:
        if backend != "auto":
            return backend, self._build(backend)
        if self.device.type != "cpu":  # the fast backends here are CPU ones
            return "torch", self._build("torch")
        reference = _torch_backend(self.model, None, self.threads)
        probe = self_check_batch(self.input_size)
        expected = reference(probe)
        for name in available_backends():  # fastest first, as bench_inference.py measures
            if name == "torch":
                self.checks.append(BackendCheck(name, True, "the reference"))
                return name, reference
            try:
                forward = self._build(name)
                agrees, note = agreement(expected, forward(probe), self.model.stride)
            except Exception as exc:  # noqa: BLE001 - a backend that fails to build is skipped
                agrees, note = False, _one_line(exc)
            self.checks.append(BackendCheck(name, agrees, note))
            if agrees:
                return name, forward
        raise AssertionError("unreachable: torch is always available")

    def _build(self, name: str) -> Forward:
        cache = self._cache_path() if name == "onnxruntime" else None
        try:
            return _BUILDERS[name](self.model, cache, self.threads)
        except ImportError as exc:
            raise ConfigError(
                f"backend {name!r} is not installed ({exc}); pip install 'ledpretext[fast]'",
                field="backend",
            ) from exc

    def _cache_path(self) -> Path | None:
        """Where the exported graph is cached: beside the checkpoint, named by its weights'
        hash (a retrained checkpoint of the same name gets a new graph)."""
        if self.checkpoint is None:
            return None
        digest = hashlib.sha256()
        for key, value in sorted(self.model.state_dict().items()):
            digest.update(key.encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        digest.update(f"{torch.__version__} opset{ONNX_OPSET}".encode())
        path = Path(self.checkpoint.path)
        return path.with_name(f"{path.name.split('.')[0]}.{digest.hexdigest()[:16]}.onnx")

    def describe(self) -> str:
        """One line: the backend in use and, after `auto`, what the self-check measured."""
        if not self.checks:
            return f"backend {self.backend}"
        parts = [f"{c.name} {'agrees' if c.agrees else 'not used'} ({c.note})" for c in self.checks]
        return f"backend {self.backend} (self-check: {'; '.join(parts)})"


def self_check_batch(size: tuple[int, int], n: int = 4) -> torch.Tensor:
    """A fixed batch of smooth random images (blobs, not noise: noise leaves near-ties in P)."""
    width, height = size
    generator = torch.Generator().manual_seed(0)
    coarse = torch.rand(n, 3, max(2, height // 8), max(2, width // 8), generator=generator)
    return torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear")


# Float32 kernels differ in summation order: maps within this share of their scale agree.
MAP_TOLERANCE = 1e-3


def agreement(
    expected: tuple[torch.Tensor, ...], got: tuple[torch.Tensor, ...], stride: readout.Stride
) -> tuple[bool, str]:
    """Whether a backend's output is the reference's up to float rounding: every map within
    MAP_TOLERANCE of its scale, the same argmax cell wherever the reference's top two logits are
    apart by more than the maps differ, headings within HEADING_TOLERANCE_DEG."""
    got = tuple(g.to(e.device) for g, e in zip(got, expected, strict=True))
    for key, g, e in zip(OUTPUT_KEYS, got, expected, strict=True):
        if g.shape != e.shape:
            return False, f"{key} of shape {tuple(g.shape)}, expected {tuple(e.shape)}"
        worst = float((g - e).abs().max())
        if not worst <= MAP_TOLERANCE * (1.0 + float(e.abs().max())):  # NaN fails too
            return False, f"{key} differs by {worst:.2g}"
    ref = ModelOutput(**dict(zip(OUTPUT_KEYS, expected, strict=True)))
    out = ModelOutput(**dict(zip(OUTPUT_KEYS, got, strict=True)))
    diff = float((out.p_logit - ref.p_logit).abs().max())
    read = readout.Readout(stride)
    a, b = read(ref), read(out)
    top2 = ref.p_logit.flatten(1).topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 2 * diff
    if not bool((a.uv[clear] == b.uv[clear]).all()):
        return False, "a different argmax cell"
    dpsi = float(readout.wrap_angle(a.psi - b.psi).abs().max().rad2deg())
    note = f"max P logit difference {diff:.1e}, heading {dpsi:.3f} deg"
    return dpsi <= HEADING_TOLERANCE_DEG, note


def peak_mass(p_n: torch.Tensor) -> torch.Tensor:
    """(B,) mass of the normalized map (B, h, w) in the 3x3 cells around its argmax."""
    pooled = torch.nn.functional.avg_pool2d(p_n[:, None], 3, stride=1, padding=1) * 9.0
    at = p_n.flatten(1).argmax(dim=1)
    return pooled.flatten(1).gather(1, at[:, None])[:, 0]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:200]
