"""Server settings: where data and runs live, where to bind, and the access token rule.

Bound to loopback, the dashboard is open to the local user only and needs no token (unless one is
set in the environment). Bound to anything else, every API request and every 3D-scene connection
must carry a token: the one in `LEDPRETEXT_TOKEN`, or one generated at start and printed.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ledpretext.errors import ConfigError

TOKEN_ENV = "LEDPRETEXT_TOKEN"  # environment variable that sets the access token
TOKEN_COOKIE = "ledpretext_token"  # cookie the page and the 3D scene carry the token in


@dataclass(frozen=True)
class Settings:
    data_dir: Path = Path("data")  # recordings (*.mcap) are listed below this folder
    runs_dir: Path = Path("runs")  # checkpoints (*.safetensors) and evaluations below this folder
    host: str = "127.0.0.1"  # interface to bind; anything but loopback requires the token
    port: int = 8000  # HTTP port of the dashboard
    viser_port: int | None = 8081  # port of the 3D scene (viser); None disables the scene
    token: str | None = None  # access token; None = the rule above (see `resolved`)
    cache_dir: Path | None = None  # computed maps; None = <runs_dir>/.cache
    cache_max_mb: float = 512.0  # bound of the on-disk map cache; least recently used go first
    memory_cache_items: int = 256  # maps kept in memory as well (hot frames during playback)
    device: str = "cpu"  # torch device for inference
    # torch CPU threads for inference (one request at a time per model): one, as
    # benchmarks/bench_inference.py measures a second thread slowing a request down here
    torch_threads: int = 1
    # Inference backend (ledpretext.predictor): "auto" takes the fastest that agrees with torch.
    inference_backend: Literal["auto", "torch", "compiled", "onnxruntime"] = "auto"
    max_jobs: int = 1  # training / evaluation jobs that run at once (each is its own process)
    job_cancel_grace_s: float = 15.0  # a cancelled job gets SIGTERM, then SIGKILL after this
    jobs: bool = True  # launch jobs from the page (needs a writable runs folder)

    @property
    def exposed(self) -> bool:
        """True when bound to an address other machines can reach."""
        return not is_loopback(self.host)

    @property
    def maps_cache_dir(self) -> Path:
        return (self.cache_dir or self.runs_dir / ".cache") / "maps"

    @property
    def exports_dir(self) -> Path:
        return (self.cache_dir or self.runs_dir / ".cache") / "exports"

    def resolved(self) -> Settings:
        """Absolute folders, and the token filled in: explicit, else env, else generated if exposed."""
        token = self.token or os.environ.get(TOKEN_ENV) or None
        if token is None and self.exposed:
            token = secrets.token_urlsafe(24)
        if token is not None and not re.fullmatch(r"[A-Za-z0-9._~-]{8,256}", token):
            raise ConfigError(
                "must be 8-256 URL-safe characters (letters, digits, . _ ~ -)", field=TOKEN_ENV
            )
        if self.viser_port and self.viser_port == self.port:
            raise ConfigError(
                f"port {self.port} is the dashboard's own; the 3D scene needs another",
                field="viser_port",
            )
        if self.max_jobs < 1:
            raise ConfigError(f"must be >= 1, got {self.max_jobs}", field="max_jobs")
        return dataclasses.replace(
            self,
            data_dir=Path(self.data_dir).expanduser().resolve(),
            runs_dir=Path(self.runs_dir).expanduser().resolve(),
            cache_dir=None if self.cache_dir is None else Path(self.cache_dir).resolve(),
            token=token,
        )


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost: assume it is reachable from outside
