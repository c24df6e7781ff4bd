"""The FastAPI app of docs/api.md section 3. Routes are thin: they call the Registry/Session.

The model is loaded once in the lifespan and shared by every session; sessions live in a
Registry built there too. Nothing heavy happens at import time.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import time
from contextlib import asynccontextmanager
from math import ceil
from pathlib import Path
from typing import Annotated

import open3d as o3d
import uvicorn
from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    HTTPException,
    Query,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from colde_core import tum
from colde_core.camera import camera_from_json, check_mask
from colde_core.inference import ModelFolder
from colde_core.meshio import MESH_FORMATS
from fusion.config import live_config, load_config
from server import exports, reports
from server.edge import HostGuard, TokenThrottle
from server.metrics import Metrics
from server.session import Registry, Session, SessionError, describe_session
from server.settings import Settings

log = logging.getLogger("colde.server")
API_VERSION = 1
STATIC = Path(__file__).parent / "static"


class CreateSession(BaseModel):
    camera: dict | None = None


def authorized(settings: Settings, header: str | None, query: str | None = None) -> bool:
    if not settings.token:
        return True
    presented = query
    if header and header.lower().startswith("bearer "):
        presented = header[7:].strip()
    return presented is not None and secrets.compare_digest(presented, settings.token)


def token_check(state, client: str, header: str | None, query: str | None = None) -> float | None:
    """The API token of one request or websocket, wrong tokens throttled per client address: None
    when it may go on, 0 for a missing or wrong token (counted), or the seconds until a throttled
    client may try again."""
    if not state.settings.token:
        return None
    wait = state.throttle.retry_after(client)
    if wait > 0:
        return wait
    if not authorized(state.settings, header, query):
        state.throttle.failed(client)
        state.metrics.auth_failures += 1
        return 0.0
    return None


def require_token(request: Request) -> None:
    """The API token (``token_check``): 401 when missing or wrong, 429 with ``Retry-After`` when throttled."""
    client = request.client.host if request.client else ""
    wait = token_check(request.app.state, client, request.headers.get("authorization"))
    if wait is None:
        return
    if wait > 0:
        raise HTTPException(
            429, f"too many wrong tokens from {client}: retry in {wait:.0f} s", headers={"Retry-After": str(ceil(wait))}
        )
    raise HTTPException(
        401, "missing or wrong API token (Authorization: Bearer <token>)", headers={"WWW-Authenticate": "Bearer"}
    )


def get_registry(request: Request) -> Registry:
    return request.app.state.registry


def docs_token(request: Request) -> None:
    """/docs, /openapi.json and /metrics: behind the token unless the server runs --open-docs."""
    if not request.app.state.settings.open_docs:
        require_token(request)


Auth = Annotated[None, Depends(require_token)]
Docs = Annotated[None, Depends(docs_token)]
Reg = Annotated[Registry, Depends(get_registry)]


# One router per resource: the service itself (health, metrics, the API's own docs), the viewer,
# the sessions (state, stream, mesh, holes, trajectory) and the plain /mesh download.
service_routes = APIRouter()
viewer_routes = APIRouter()
sessions_routes = APIRouter(prefix="/v1/sessions")
downloads_routes = APIRouter()


@service_routes.get("/openapi.json", include_in_schema=False)
async def openapi(request: Request, _: Docs):
    return JSONResponse(request.app.openapi())


@service_routes.get("/docs", include_in_schema=False)
async def docs(request: Request, _: Docs):
    from fastapi.openapi.docs import get_swagger_ui_html

    return get_swagger_ui_html(openapi_url="/openapi.json", title=request.app.title)


@service_routes.get("/healthz")
async def healthz(request: Request):
    reg = request.app.state.registry
    model = request.app.state.model
    faults = reg.faults()
    # the model's folder name only: no file path leaves the server
    return {
        "status": "degraded" if faults else "ok",
        "faults": faults,
        "api_version": API_VERSION,
        "sessions": len(reg.sessions),
        "model": Path(model.path).name,
        "providers": model.providers,
        "precision": model.precision,
        "inference_precision": model.runtime_precision,
        "fallbacks": model.fallbacks,
        "input": {"height": model.height, "width": model.width},
    }


@sessions_routes.post("", status_code=201)
async def create_session(_: Auth, reg: Reg, body: CreateSession | None = None):
    camera, mask = None, None
    if body is not None and body.camera is not None:
        try:
            camera = camera_from_json(body.camera)
            mask = check_mask(body.camera.get("mask"), camera.width, camera.height)
        except ValueError as e:
            raise HTTPException(422, str(e)) from None
    s = await asyncio.to_thread(reg.create, camera, mask)
    return {"session_id": s.id, "stream": f"/v1/sessions/{s.id}/stream"}


@sessions_routes.get("")
async def list_sessions(_: Auth, reg: Reg):
    """Extension: every session, most recently active first (the viewer's picker)."""
    items = sorted(reg.sessions.values(), key=lambda s: s.last_activity, reverse=True)
    return {
        "sessions": [
            {
                "session_id": s.id,
                "frames": s.counts["received"],
                "tracking": s.state,
                "idle_s": round(time.time() - s.last_activity, 1),
            }
            for s in items
        ]
    }


@sessions_routes.get("/{sid}/frame.jpg")
async def latest_frame(sid: str, _: Auth, reg: Reg):
    """Extension: the newest processed frame, small (memory only, never stored)."""
    return await asyncio.to_thread(_image, reg.get(sid), "frame", "image/jpeg")


@sessions_routes.get("/{sid}/depth.png")
async def latest_depth(sid: str, _: Auth, reg: Reg):
    """Extension: the newest predicted depth map, colour-coded (near = red, far = blue)."""
    return await asyncio.to_thread(_image, reg.get(sid), "depth", "image/png")


@viewer_routes.get("/", include_in_schema=False)
async def viewer():
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@sessions_routes.get("/{sid}")
async def session_state(sid: str, _: Auth, reg: Reg):
    return describe_session(reg.get(sid))


@sessions_routes.get("/{sid}/mesh")
async def session_mesh(request: Request, sid: str, _: Auth, reg: Reg, format: str = Query("ply")):
    return await download(request, ready(reg.get(sid)), format)


@sessions_routes.get("/{sid}/holes")
async def session_holes(sid: str, _: Auth, reg: Reg):
    return ready(reg.get(sid)).recon.latest.report.to_json()


def ready(session: Session) -> Session:
    """A session restored from its snapshot answers its mesh and holes only once they are rebuilt:
    before, an empty mesh and no holes would read as "nothing missed" (503, ``Retry-After``)."""
    if session.restoring:
        raise HTTPException(
            503,
            f"session {session.id} is restoring: its mesh and holes come back in a few seconds",
            headers={"Retry-After": "2"},
        )
    return session


@sessions_routes.get("/{sid}/report.json")
async def session_report_json(sid: str, _: Auth, reg: Reg, speed_limit: float | None = Query(None)):
    """The withdrawal report's content (docs/api.md), the report so far during a stream."""
    session = ready(reg.get(sid))
    limit = _speed_limit(speed_limit, reg.settings)
    return await asyncio.to_thread(reports.session_report, session, limit)


@sessions_routes.get("/{sid}/report")
async def session_report_page(sid: str, _: Auth, reg: Reg, speed_limit: float | None = Query(None)):
    """The withdrawal report as one self-contained HTML page (images inline, no external request)."""
    session = ready(reg.get(sid))
    limit = _speed_limit(speed_limit, reg.settings)
    page = await asyncio.to_thread(reports.session_report, session, limit, True)
    return HTMLResponse(page, headers={"Cache-Control": "no-store"})


def _speed_limit(value: float | None, settings: Settings) -> float:
    try:
        return reports.check_speed_limit(value, settings.report_speed_limit_mm_s)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None


@sessions_routes.get("/{sid}/trajectory")
async def session_trajectory(sid: str, _: Auth, reg: Reg):
    # off the event loop: the trajectory waits for the map's lock, which the refiner holds for a frame
    frames, poses = await asyncio.to_thread(reg.get(sid).recon.trajectory)
    return PlainTextResponse(tum.text(frames, poses))


@sessions_routes.delete("/{sid}", status_code=204)
async def delete_session(sid: str, _: Auth, reg: Reg):
    reg.get(sid)
    await asyncio.to_thread(reg.delete, sid)
    return Response(status_code=204)


@downloads_routes.get("/mesh")
async def mesh(request: Request, _: Auth, reg: Reg, session: str | None = None, format: str = Query("ply")):
    return await download(request, ready(reg.get(session) if session else reg.latest()), format)


REPEAT_S = 1.0
"""A client gets the same mesh version in the same format at most once in this many seconds."""


async def download(request: Request, session: Session, fmt: str) -> Response:
    """The session's mesh, off the event loop (frames keep arriving) and at a bounded cost: each
    version is encoded once (``server/exports.py``), a conditional request for it is answered 304,
    and a client asking again for the version it was just sent waits until ``REPEAT_S`` has passed
    (a download loop then costs a transfer a second, not a core)."""
    version = session.recon.latest.version
    tag = f'"{session.id}-{version}-{fmt}"'
    if request.headers.get("if-none-match") == tag:
        return Response(status_code=304, headers={"ETag": tag})
    key = (request.client.host if request.client else "", session.id, fmt)
    served = request.app.state.downloads
    last = served.get(key)
    if last is not None and last[0] == version:
        await asyncio.sleep(max(0.0, REPEAT_S - (time.monotonic() - last[1])))
    response = await asyncio.to_thread(_mesh, session, fmt)
    response.headers["ETag"] = tag
    served[key] = (version, time.monotonic())
    if len(served) > 4096:  # many clients: forget the oldest
        for k in sorted(served, key=lambda k: served[k][1])[:1024]:
            served.pop(k, None)
    return response


@service_routes.get("/metrics")
async def metrics(_: Docs, reg: Reg):
    return PlainTextResponse(reg.metrics.render(), media_type="text/plain; version=0.0.4")


@sessions_routes.websocket("/{sid}/stream")
async def stream(ws: WebSocket, sid: str):
    await ws.accept()
    settings: Settings = ws.app.state.settings
    client = ws.client.host if ws.client else ""
    wait = token_check(ws.app.state, client, ws.headers.get("authorization"), ws.query_params.get("token"))
    if wait is not None:
        reason = "too many wrong tokens: retry later" if wait > 0 else "missing or wrong API token"
        await ws.close(code=1008, reason=reason)
        return
    reg: Registry = ws.app.state.registry
    session = reg.sessions.get(sid) or await asyncio.to_thread(reg.take_over, sid)
    if session is None:
        await ws.send_text(json.dumps({"type": "error", "error": f"no session {sid!r}"}))
        await ws.close(code=4404, reason="unknown session")
        return
    await _stream(ws, session, settings)


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Load the model once, restore the sessions, and on the way out snapshot and close them."""
    settings: Settings = app.state.settings
    o3d.utility.set_max_threads(settings.fusion_threads)  # process-wide, OpenVINO's too (docs/service.md)
    model = ModelFolder(
        settings.model,
        providers=list(settings.providers) or None,
        threads=settings.threads,
        thread_limit=settings.fusion_threads,
        normals=False,  # the map needs depth alone (colde_core.inference)
    )
    cfg = live_config(load_config(settings.recon_config))  # tracked and fused behind the answers (fusion.refiner)
    registry = Registry(settings, model, cfg, app.state.metrics, asyncio.get_running_loop())
    restored = registry.restore_all()
    app.state.registry, app.state.model = registry, model
    log.info(
        json.dumps(
            {
                "event": "started",
                "model": str(model.path),
                "providers": model.providers,
                "restored_sessions": restored,
            }
        )
    )
    janitor = asyncio.create_task(_janitor(registry, settings))
    try:
        yield
    finally:
        janitor.cancel()
        await asyncio.to_thread(registry.snapshot_all)
        await asyncio.to_thread(registry.close_all)
        exports.shutdown()


def create_app(settings: Settings) -> FastAPI:
    # /docs and /openapi.json are served by routes of ours below, behind the token unless --open-docs
    app = FastAPI(
        title="ColDE reconstruction service",
        version=str(API_VERSION),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.throttle = TokenThrottle()
    app.state.downloads = {}  # (client, session, format) -> (mesh version, when) of its last download
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["*"],
            allow_headers=["Authorization", "Content-Type"],
        )

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        """Refuse a request body over max_body_bytes before reading it (413)."""
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > settings.max_body_bytes):
            return JSONResponse(
                {"detail": f"request body over the {settings.max_body_bytes}-byte limit"}, status_code=413
            )
        if length is None and request.headers.get("transfer-encoding"):  # a chunked body of unknown size
            return JSONResponse({"detail": "send the request body with a Content-Length"}, status_code=411)
        return await call_next(request)

    @app.exception_handler(SessionError)
    async def session_error(_: Request, e: SessionError):
        return JSONResponse({"detail": str(e)}, status_code=e.status)

    @app.exception_handler(RequestValidationError)
    async def bad_body(_: Request, e: RequestValidationError):
        first = e.errors()[0] if e.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        return JSONResponse({"detail": f"{where or 'body'}: {first.get('msg', 'invalid')}"}, status_code=422)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    for router in (service_routes, viewer_routes, sessions_routes, downloads_routes):
        app.include_router(router)
    app.add_middleware(HostGuard, settings=settings)  # added last, so the outermost: before any other
    return app


def _image(session: Session, part: str, media: str) -> Response:
    found = session.preview(part)
    if found is None:
        raise HTTPException(404, "no frame processed yet")
    index, data = found
    return Response(data, media_type=media, headers={"Cache-Control": "no-store", "X-Frame-Index": str(index)})


def _mesh(session: Session, fmt: str) -> Response:
    if fmt not in MESH_FORMATS:
        raise HTTPException(422, f"format: must be one of {sorted(MESH_FORMATS)}, got {fmt!r}")
    latest = session.recon.latest
    data = session.exports.get(latest.version, latest.vertices, latest.triangles, latest.colors, fmt)
    return Response(
        data,
        media_type=MESH_FORMATS[fmt],
        headers={"Content-Disposition": f'attachment; filename="colde-{session.id}.{fmt}"'},
    )


TAKEN_OVER = 4409
"""Close code of a websocket whose session's stream a newer websocket took over."""


async def _stream(ws: WebSocket, session: Session, settings: Settings) -> None:
    """One client connection: frames in, the session's outbox out. The connection ends when the
    client goes, sends ``end``, the session is deleted or expires (close code 4404), or a newer
    websocket on the session takes its stream over (an ``error`` message, then close code 4409): one
    stream per session, and a client that reconnects after a network fault gets every answer not
    yet delivered on its new socket."""
    taken = asyncio.Event()
    if session.stream is not None:  # the older socket stops reading and sending; this one goes on
        session.stream.set()
        session.takeovers += 1
        ws.app.state.metrics.stream_takeovers += 1
        log.info(json.dumps({"event": "stream_taken_over", "session": session.id}))
    session.stream = taken
    session.connections += 1

    async def send(message: dict) -> None:
        await ws.send_text(json.dumps(message))

    reply = session.outbox.other  # every message goes through the outbox: one writer per socket
    sender = asyncio.create_task(session.outbox.send_all(send))
    superseded = asyncio.create_task(taken.wait())
    try:
        while True:
            receiver = asyncio.ensure_future(ws.receive())
            await asyncio.wait({receiver, sender, superseded}, return_when=asyncio.FIRST_COMPLETED)
            if taken.is_set():  # a newer socket holds the stream now: tell this one, directly
                receiver.cancel()
                sender.cancel()
                error = "a newer connection took this session's stream over; its answers go there"
                await ws.send_text(json.dumps({"type": "error", "error": error}))
                await ws.close(code=TAKEN_OVER, reason="stream taken over by a newer connection")
                break
            if not receiver.done():  # the outbox is done: the session ended while we waited
                receiver.cancel()
                code, reason = session.outbox.ended or (1011, "session closed")
                await ws.close(code=code, reason=reason)
                break
            msg = receiver.result()
            if msg["type"] == "websocket.disconnect":
                break
            if session.outbox.ended is not None:
                continue  # the sender closes the socket on the next turn
            if msg.get("bytes") is not None:
                session.submit(msg["bytes"])
                continue
            text = msg.get("text") or ""
            error = text_message_error(text, settings.max_text_bytes)
            if error:
                reply({"type": "error", "error": error})
                continue
            if json.loads(text).get("type") == "end":
                update = await asyncio.to_thread(session.drain)
                reply(
                    {
                        "type": "end",
                        "frames": session.counts["received"],
                        "holes": len(update.report.holes),
                        "coverage": update.report.coverage,
                    }
                )
                await _flush(session)
                await ws.close(code=1000)
                break
    except WebSocketDisconnect:
        pass
    finally:
        sender.cancel()
        superseded.cancel()
        session.connections -= 1
        if session.stream is taken:
            session.stream = None


MAX_JSON_DEPTH = 8


def text_message_error(text: str, limit: int) -> str:
    """Why a text message is refused ("" if it is the ``end`` message): size, JSON, depth, type."""
    if len(text) > limit:
        return (
            f"text message of {len(text)} characters is over the {limit}-character limit; frames go as binary messages"
        )
    depth = 0
    for ch in text:  # bounded nesting, checked before json.loads (which recurses)
        depth += ch in "[{"
        depth -= ch in "]}"
        if depth > MAX_JSON_DEPTH:
            return f"text message nested deeper than {MAX_JSON_DEPTH} levels"
    try:
        request = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        return f"text message is not JSON ({getattr(e, 'msg', e)}); frames go as binary messages"
    kind = request.get("type") if isinstance(request, dict) else None
    if kind != "end":
        return f'unknown message type {kind!r}: the only text message is {{"type": "end"}}'
    return ""


async def _flush(session: Session, timeout: float = 30.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while session.outbox.messages and loop.time() < deadline:
        await asyncio.sleep(0.01)


async def _janitor(registry: Registry, settings: Settings) -> None:
    while True:
        await asyncio.sleep(min(5.0, settings.idle_timeout_s / 4))
        try:
            await asyncio.to_thread(registry.expire_idle)
        except Exception:
            log.exception("idle expiry failed")


class DrainingServer(uvicorn.Server):
    """uvicorn's server, answering every frame it accepted before it closes the websockets (1012) on
    SIGTERM: the sessions stop queueing, their queued frames are processed and answered, and the
    answers leave for the connected clients; then uvicorn's own shutdown and the snapshots."""

    async def shutdown(self, *args, **kwargs) -> None:
        registry = getattr(self.config.app.state, "registry", None) if hasattr(self.config.app, "state") else None
        if registry is not None:
            await asyncio.to_thread(registry.drain_all, 30.0)
            await registry.flush_all(5.0)
        await super().shutdown(*args, **kwargs)
