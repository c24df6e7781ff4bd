"""``colde-serve``: parse, build the app, run uvicorn."""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys


class JsonLogFormatter(logging.Formatter):
    """One JSON object per line; messages that are JSON already are merged in."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S"),
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        msg = record.getMessage()
        try:
            parsed = json.loads(msg)
            entry.update(parsed if isinstance(parsed, dict) else {"message": msg})
        except json.JSONDecodeError:
            entry["message"] = msg
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


SECRET_QUERY = re.compile(r"((?:^|[?&])(?:token|access_token|api_key)=)[^&\s\"]*", re.IGNORECASE)


def redact(text: str) -> str:
    """Query parameters that carry a secret, with their values replaced by ***."""
    return SECRET_QUERY.sub(r"\1***", text)


class RedactSecrets(logging.Filter):
    """No token in any log line: the access log's request line carries ``?token=...`` for
    websocket clients that cannot set a header."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.args:
            record.args = tuple(
                redact(a) if isinstance(a, str) else a
                for a in (record.args if isinstance(record.args, tuple) else (record.args,))
            )
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        return True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colde-serve",
        description="Run the ColDE reconstruction service (docs/api.md section 3). "
        "Settings also come from COLDE_* environment variables.",
    )
    p.add_argument("--host", help="bind address (default 127.0.0.1; COLDE_HOST)")
    p.add_argument("--port", type=int, help="port (default 8000; COLDE_PORT)")
    p.add_argument("--model", help="model folder (default: the shipped models/colde-phantom; COLDE_MODEL)")
    p.add_argument("--token", help="API token (or COLDE_API_TOKEN); without one the API is open")
    p.add_argument("--max-sessions", type=int, help="concurrent sessions (default 4)")
    p.add_argument("--data-dir", help="snapshot sessions here and restore them on start")
    p.add_argument(
        "--snapshot-interval",
        type=float,
        dest="snapshot_interval_s",
        help="seconds between snapshots of a changed session (default 10)",
    )
    p.add_argument(
        "--idle-timeout", type=float, dest="idle_timeout_s", help="end sessions idle this many seconds (default 1800)"
    )
    p.add_argument(
        "--queue-frames", type=int, help="frames waiting per session before the oldest is dropped (default 2)"
    )
    p.add_argument("--max-frame-bytes", type=int, help="largest accepted websocket message (default 8 MiB)")
    p.add_argument(
        "--threads",
        type=int,
        help="network runtime threads (ONNX Runtime intra-op; OpenVINO at "
        "most --fusion-threads, which is process-wide)",
    )
    p.add_argument(
        "--fusion-threads",
        type=int,
        help="Open3D threads for tracking and fusion in the server process, "
        "a process-wide oneTBB limit that OpenVINO shares (default 1; "
        "0: none)",
    )
    p.add_argument(
        "--provider",
        action="append",
        dest="providers",
        help="runtime, in order: an ONNX Runtime execution provider (CUDAExecutionProvider, "
        "CPUExecutionProvider, ...) or OpenVINO (default: the first of "
        "TensorRT, CUDA, OpenVINO, CPU installed here)",
    )
    p.add_argument("--recon-config", help="JSON file of fusion/config.py settings for every session")
    p.add_argument(
        "--session-memory-mb",
        type=float,
        help="per-session memory budget checked when a session is created (default 1536)",
    )
    p.add_argument("--max-body-bytes", type=int, help="largest HTTP request body (default 65536)")
    p.add_argument(
        "--open-docs",
        action="store_true",
        default=None,
        help="serve /docs, /openapi.json and /metrics without the token",
    )
    p.add_argument(
        "--cors-origin",
        action="append",
        dest="cors_origins",
        help="a browser origin allowed to call the API (repeat; default none)",
    )
    p.add_argument(
        "--server-name",
        help="this server's name when several share --data-dir behind a load "
        "balancer (prefixes its session ids; docs/service.md)",
    )
    p.add_argument("--log-level", help="debug, info, warning (default info)")
    add_edge_arguments(p)
    return p


def add_edge_arguments(p: argparse.ArgumentParser) -> None:
    """The limits at the edge (``server/edge.py``)."""
    p.add_argument(
        "--allowed-host",
        action="append",
        dest="allowed_hosts",
        help="a Host name answered besides loopback and the bind address (repeat); others get 421",
    )
    p.add_argument("--max-header-bytes", type=int, help="largest request line and headers (default 16384)")
    p.add_argument(
        "--header-timeout", type=float, dest="header_timeout_s", help="seconds for a request's headers (default 10)"
    )
    p.add_argument("--max-connections", type=int, help="connections served at once; then 503 (default 256)")
    p.add_argument(
        "--no-report-pictures",
        dest="report_pictures",
        action="store_false",
        default=None,
        help="keep no small frames for the withdrawal report's thumbnails (none on disk either)",
    )
    p.add_argument(
        "--report-speed-limit-mm-s", type=float, help="the report marks withdrawal faster than this (default 15)"
    )
    p.add_argument("--min-free-mb", type=float, help="free space --data-dir must have at start (default 512)")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import uvicorn

    from server.app import DrainingServer, create_app
    from server.edge import uvicorn_options
    from server.settings import Settings

    overrides = {k: v for k, v in vars(args).items() if v is not None}
    for key in ("providers", "cors_origins", "allowed_hosts"):
        if key in overrides:
            overrides[key] = tuple(overrides[key])
    try:
        settings = Settings.from_env(**overrides)
        settings.check_data_dir()
    except ValueError as e:
        print(f"colde-serve: error: {e}", file=sys.stderr)
        return 2
    handler = logging.StreamHandler()
    handler.setFormatter(JsonLogFormatter())
    handler.addFilter(RedactSecrets())
    logging.basicConfig(level=settings.log_level.upper(), handlers=[handler], force=True)
    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level, **uvicorn_options(settings)
    )
    for name in ("uvicorn", "uvicorn.access", "uvicorn.error"):  # uvicorn installs its own handlers
        for h in logging.getLogger(name).handlers:
            h.addFilter(RedactSecrets())
    DrainingServer(config).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
