"""Service settings: one typed object, filled from the command line and ``COLDE_*`` variables."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path


def shipped_model() -> str:
    return str(Path(__file__).resolve().parents[1] / "models" / "colde-phantom")


@dataclass
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    model: str = field(default_factory=shipped_model)
    """Model folder (docs/api.md section 2); the shipped phantom model by default."""
    token: str | None = None
    """API token; every route but /healthz then needs ``Authorization: Bearer <token>``."""
    max_sessions: int = 4
    """More concurrent sessions than this: 503."""
    data_dir: str | None = None
    """Where sessions are snapshotted (fused volume, trajectory, holes) and restored from."""
    snapshot_interval_s: float = 10.0
    """How often a session with new frames is snapshotted to ``data_dir``."""
    idle_timeout_s: float = 1800.0
    """A session with no frames and no client for this long is ended."""
    queue_frames: int = 2
    """Frames waiting per session; when full the oldest waiting frame is dropped (newest wins)."""
    max_frame_bytes: int = 8 * 1024 * 1024
    """Largest accepted websocket message."""
    threads: int | None = None
    """Threads of the network runtime (default: its own choice; OpenVINO at most ``fusion_threads``
    when that is set, since Open3D's limit is oneTBB's for the whole process and OpenVINO runs on it)."""
    fusion_threads: int = 1
    """Open3D's threads in this process (tracking and fusion; the mesher process has its own). One: each session's
    refiner then takes one core at its lowered priority and leaves the rest to the networks (at a few thousand points
    ICP ran as fast on one thread as on two here). 0: Open3D's own choice."""
    providers: tuple[str, ...] = ()
    """Runtimes in order: ONNX Runtime execution providers or "OpenVINO" (default: the first of
    TensorRT, CUDA, OpenVINO, CPU installed here; see colde_core/inference.py)."""
    session_memory_mb: float = 1536.0
    """Per-session memory budget checked at POST /v1/sessions: undistortion maps plus the TSDF's
    voxel budget (fusion volume.max_blocks, about 10 KiB a block); over it: 422 with the reason."""
    max_body_bytes: int = 65536
    """Largest HTTP request body (a session's camera is a few hundred bytes); over it: 413."""
    max_text_bytes: int = 4096
    """Largest websocket text message (the only one is {"type": "end"}); over it: an error message."""
    open_docs: bool = False
    """Serve /docs, /openapi.json and /metrics without the token (they need it by default)."""
    cors_origins: tuple[str, ...] = ()
    """Browser origins allowed to call the API from other pages (none by default: CORS closed)."""
    server_name: str = ""
    """This server's name when several share one --data-dir behind a load balancer: it prefixes
    the session ids it creates (the balancer routes on it) and marks the snapshots it owns;
    lowercase letters and digits, up to 16. Empty: a single server."""
    recon_config: str | None = None
    """Optional JSON file of fusion/config.py overrides for every session."""
    log_level: str = "info"
    allowed_hosts: tuple[str, ...] = ()
    """``Host`` names answered besides loopback and the bind address (any, when bound to every
    interface and none is given); another Host gets 421 (``server/edge.py``)."""
    max_header_bytes: int = 16384
    """Largest request line and headers of a request; over it the connection is refused (h11)."""
    header_timeout_s: float = 10.0
    """A new connection whose first request's headers are not in within this is closed."""
    max_connections: int = 256
    """Connections served at once; beyond them a new one is answered 503."""
    report_pictures: bool = True
    """Keep a small picture of every few frames for the report's thumbnails (also in the snapshot)."""
    report_speed_limit_mm_s: float = 15.0
    """The withdrawal report marks the stretches faster than this (``?speed_limit=`` overrides it)."""
    min_free_mb: float = 512.0
    """``data_dir`` must have this much free space at start (a session's snapshot is tens of MB)."""

    @classmethod
    def from_env(cls, **overrides) -> Settings:
        """Defaults, then ``COLDE_<FIELD>`` variables (e.g. COLDE_API_TOKEN, COLDE_MAX_SESSIONS), then overrides."""
        values = {}
        env_names = {f.name: f"COLDE_{f.name.upper()}" for f in fields(cls)}
        env_names["token"] = "COLDE_API_TOKEN"
        for f in fields(cls):
            raw = os.environ.get(env_names[f.name])
            if raw is None:
                continue
            if f.name in ("providers", "cors_origins", "allowed_hosts"):
                values[f.name] = tuple(p for p in raw.split(",") if p)
            elif f.type == "bool":
                values[f.name] = raw.lower() in ("1", "true", "yes")
            elif f.type in ("int", "int | None"):
                values[f.name] = int(raw)
            elif f.type == "float":
                values[f.name] = float(raw)
            else:
                values[f.name] = raw
        values.update({k: v for k, v in overrides.items() if v is not None})
        s = cls(**values)
        s.validate()
        return s

    def validate(self) -> None:
        if self.max_sessions < 1:
            raise ValueError(f"max_sessions must be at least 1, got {self.max_sessions}")
        if self.fusion_threads < 0:
            raise ValueError(f"fusion_threads must be 0 (Open3D's choice) or more, got {self.fusion_threads}")
        if self.queue_frames < 1:
            raise ValueError(f"queue_frames must be at least 1, got {self.queue_frames}")
        if self.max_frame_bytes < 1024:
            raise ValueError(f"max_frame_bytes must be at least 1024, got {self.max_frame_bytes}")
        if self.server_name and not re.fullmatch(r"[a-z0-9]{1,16}", self.server_name):
            raise ValueError(f"server_name must be up to 16 lowercase letters and digits, got {self.server_name!r}")
        if self.max_header_bytes < 1024 or self.header_timeout_s <= 0 or self.max_connections < 8:
            raise ValueError(
                "max_header_bytes must be at least 1024, header_timeout_s positive, max_connections at least 8"
            )
        if self.session_memory_mb <= 0 or self.max_body_bytes < 1024 or self.max_text_bytes < 64:
            raise ValueError(
                "session_memory_mb must be positive, max_body_bytes at least 1024, max_text_bytes at least 64"
            )
        if not (Path(self.model) / "depth_normal.onnx").is_file():
            raise ValueError(f"model {self.model}: no depth_normal.onnx there (not a ColDE model folder)")

    def check_data_dir(self) -> None:
        """``data_dir`` exists or can be made, can be written, and has ``min_free_mb`` free: a
        ValueError that says which is not true (at start, not at the first snapshot)."""
        if self.data_dir is None:
            return
        import shutil
        import tempfile

        folder = Path(self.data_dir) / "sessions"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-", delete=True) as f:
                f.write(b"colde")
                f.flush()
        except OSError as e:
            raise ValueError(f"--data-dir {self.data_dir}: cannot write there ({e.strerror or e})") from None
        free = shutil.disk_usage(folder).free / 2**20
        if free < self.min_free_mb:
            raise ValueError(
                f"--data-dir {self.data_dir}: {free:.0f} MB free, under the {self.min_free_mb:.0f} MB "
                "a session's snapshots need (--min-free-mb)"
            )
