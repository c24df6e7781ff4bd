"""A small client for the service, and ``colde-stream`` on top of it.

client = ColdeClient("http://127.0.0.1:8000", token=None)
sid = client.create_session(camera)["session_id"]
summary = asyncio.run(client.stream(sid, jpeg_frames, fps=20, on_message=print))
open("mesh.ply", "wb").write(client.mesh(sid))
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import httpx


class ServiceError(RuntimeError):
    pass


class ColdeClient:
    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            raise ServiceError(f"{r.request.method} {r.request.url.path}: HTTP {r.status_code}: {detail}")
        return r

    # -- HTTP ------------------------------------------------------------------------------------
    def health(self) -> dict:
        return self._check(self.http.get("/healthz")).json()

    def wait_until_up(self, timeout: float = 60.0) -> dict:
        """Poll /healthz until the service answers (e.g. right after starting it)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.health()
            except (httpx.HTTPError, ServiceError):
                if time.monotonic() > deadline:
                    raise ServiceError(f"{self.url}: no answer on /healthz within {timeout:g} s") from None
                time.sleep(0.25)

    def create_session(self, camera: dict | None = None) -> dict:
        return self._check(self.http.post("/v1/sessions", json={"camera": camera} if camera else {})).json()

    def state(self, sid: str) -> dict:
        return self._check(self.http.get(f"/v1/sessions/{sid}")).json()

    def holes(self, sid: str) -> dict:
        return self._check(self.http.get(f"/v1/sessions/{sid}/holes")).json()

    def mesh(self, sid: str, fmt: str = "ply") -> bytes:
        return self._check(self.http.get(f"/v1/sessions/{sid}/mesh", params={"format": fmt})).content

    def trajectory(self, sid: str) -> str:
        return self._check(self.http.get(f"/v1/sessions/{sid}/trajectory")).text

    def report(self, sid: str, page: bool = True) -> str | dict:
        """The withdrawal report: the HTML page, or (``page=False``) its JSON content."""
        r = self._check(self.http.get(f"/v1/sessions/{sid}/report" + ("" if page else ".json")))
        return r.text if page else r.json()

    def delete(self, sid: str) -> None:
        self._check(self.http.delete(f"/v1/sessions/{sid}"))

    # -- websocket -------------------------------------------------------------------------------
    def stream_url(self, sid: str) -> str:
        return self.url.replace("http://", "ws://", 1).replace("https://", "wss://", 1) + f"/v1/sessions/{sid}/stream"

    async def stream(
        self,
        sid: str,
        frames: Iterable[bytes],
        fps: float | None = None,
        on_message: Callable[[dict], None] | None = None,
        end: bool = True,
    ) -> dict:
        """Send encoded frames (paced at ``fps`` when given), collect every answer; returns the
        ``end`` message (or a summary when ``end`` is False)."""
        import websockets

        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        answers: dict[str, int] = {}
        last: dict = {}
        sent = 0
        async with websockets.connect(self.stream_url(sid), additional_headers=headers, max_size=None) as ws:
            done = asyncio.Event()

            async def receive():
                nonlocal last
                async for text in ws:
                    msg = json.loads(text)
                    if msg["type"] == "frame":
                        answers[msg["status"]] = answers.get(msg["status"], 0) + 1
                    if on_message:
                        on_message(msg)
                    if msg["type"] == "end":
                        last = msg
                        break
                done.set()

            reader = asyncio.create_task(receive())
            try:
                t0 = time.perf_counter()
                for data in frames:
                    if fps:
                        delay = t0 + sent / fps - time.perf_counter()
                        if delay > 0:
                            await asyncio.sleep(delay)
                    await ws.send(data)
                    sent += 1
                if end:
                    await ws.send(json.dumps({"type": "end"}))
                    await reader
                else:
                    while sum(answers.values()) < sent and not done.is_set():
                        await asyncio.sleep(0.02)
            finally:
                # the connection may have died under the sender: the reader's error is collected, not left unretrieved
                if not reader.done():
                    reader.cancel()
                await asyncio.gather(reader, return_exceptions=True)
        return last or {"type": "summary", "frames": sent, "answers": answers}


def encode_frames(seq, quality: int = 90) -> Iterable[bytes]:
    import cv2

    for i in range(len(seq)):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise ServiceError(f"frame {i}: JPEG encoding failed")
        yield buf.tobytes()


def write_picture(out: Path, title: str = "") -> Path:
    """picture.png from a folder's mesh.ply, holes.json and trajectory.txt (mesh, holes, path)."""
    import cv2
    import numpy as np

    from colde_core import tum
    from colde_core.meshio import read_coloured_mesh
    from fusion.holes import HoleReport
    from fusion.picture import picture

    v, t, c = read_coloured_mesh(out / "mesh.ply")
    v, t = v.astype(np.float32), t.astype(np.int32)
    c = c if c is not None else np.full((len(v), 3), 0.7, np.float32)
    text = (out / "trajectory.txt").read_text().strip()
    poses = tum.read(out / "trajectory.txt")[1] if text else None
    report = HoleReport.from_json(json.loads((out / "holes.json").read_text()))
    path = out / "picture.png"
    cv2.imwrite(str(path), cv2.cvtColor(picture(v, t, c, poses, report, title=title), cv2.COLOR_RGB2BGR))
    return path


def stream_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colde-stream",
        description="Stream a video or sequence folder to a running colde-serve, show live coverage, save the results.",
    )
    p.add_argument("input", help="colde-seq / C3VD / SimCol3D folder, image folder or video file")
    p.add_argument("--server", default="http://127.0.0.1:8000", help="service URL (default %(default)s)")
    p.add_argument("--token", help="API token (or COLDE_API_TOKEN)")
    p.add_argument("--fps", type=float, help="send rate (default: the input's frame rate; 0 = as fast as possible)")
    p.add_argument("--camera", help="camera.json for a video or image folder")
    p.add_argument("--session", help="continue this session instead of creating one")
    p.add_argument("--out", help="save mesh.ply, holes.json and trajectory.txt here at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def stream_main(argv: list[str] | None = None) -> int:
    args = stream_parser().parse_args(argv)
    import os

    from tqdm import tqdm

    from colde_core.camera import camera_to_json
    from colde_core.fovmask import field_of_view, mask_json
    from colde_core.readers import DatasetError, open_sequence
    from fusion.holes import coverage_text

    token = args.token or os.environ.get("COLDE_API_TOKEN")
    try:
        seq = open_sequence(args.input, camera=args.camera)
        mask, source, circle = field_of_view(seq)
        mask_body = None
        if mask is not None:  # the field of view travels with the session's camera (contract 1.1)
            mask_body = mask_json(mask, circle)
            print(f"field of view: {source}")
        client = ColdeClient(args.server, token)
        client.health()
        sid = args.session or client.create_session(camera_to_json(seq.intrinsics, mask_body))["session_id"]
    except (DatasetError, ValueError, FileNotFoundError, ServiceError, httpx.HTTPError) as e:
        print(f"colde-stream: error: {e}", file=sys.stderr)
        return 2
    fps = seq.fps if args.fps is None else (args.fps or None)
    bar = tqdm(total=len(seq), desc=f"colde-stream {sid}", unit="frame", disable=args.quiet)
    status = {"tracked": 0, "lost": 0, "dropped": 0, "rejected": 0, "skipped": 0}
    skipped: dict[str, list[int]] = {}

    def on_message(msg: dict) -> None:
        if msg["type"] == "frame":
            status[msg["status"]] = status.get(msg["status"], 0) + 1
            bar.update(1)
            if msg["status"] == "rejected":
                tqdm.write(f"frame {msg['index']}: rejected: {msg.get('error')}")
            elif msg["status"] == "skipped":
                skipped.setdefault(str(msg.get("reason", "")).split(" (")[0].split(":")[0], []).append(msg["index"])
        cov = msg.get("coverage") or {}
        bar.set_postfix(
            coverage=coverage_text(cov),
            holes=cov.get("holes", 0),
            lost=status["lost"],
            dropped=status["dropped"],
            refresh=False,
        )

    t0 = time.monotonic()
    try:
        end = asyncio.run(client.stream(sid, encode_frames(seq), fps=fps, on_message=on_message))
    except (OSError, ServiceError) as e:
        print(f"colde-stream: error: {e}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    cov = end.get("coverage", {})
    for why, ix in skipped.items():
        print(
            f"skipped {len(ix)} frames: {why} (frames {', '.join(map(str, ix[:20]))}{', ...' if len(ix) > 20 else ''})"
        )
    print(
        f"session {sid}: {end.get('frames')} frames ({status['tracked']} "
        f"tracked, {status['lost']} lost, {status['dropped']} dropped, "
        f"{status['rejected']} rejected, {status['skipped']} skipped); "
        f"coverage {coverage_text(cov, 1)}, {end.get('holes')} holes"
    )
    print(sustained(status, time.monotonic() - t0, fps, client.state(sid).get("refiner")))
    if args.out:
        save_results(client, sid, Path(args.out))
    return 0


def sustained(status: dict[str, int], seconds: float, fps: float | None, refiner: dict | None) -> str:
    """The rate a stream sustained: frames answered (of them light: their motion alone while the
    map was behind), refined into the map, and dropped."""
    answered = status["tracked"] + status["lost"]
    sent = sum(status.values())
    rate = f" of {fps:g}" if fps else ""
    light = f" ({refiner['light']} light: their motion alone while the map was behind)" if refiner else ""
    mapped = f"; {refiner['refined']} refined into the map" if refiner else ""
    return (
        f"sustained: {answered / max(seconds, 1e-6):.1f}{rate} frames a second answered{light}{mapped}; "
        f"{status['dropped']} of {sent} frames dropped ({100 * status['dropped'] / max(1, sent):.1f}%)"
    )


def save_results(client: ColdeClient, sid: str, out: Path) -> None:
    """mesh.ply, holes.json, trajectory.txt, picture.png and report.html of session ``sid`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh.ply").write_bytes(client.mesh(sid))
    (out / "holes.json").write_text(json.dumps(client.holes(sid), indent=2))
    (out / "trajectory.txt").write_text(client.trajectory(sid))
    write_picture(out, title=f"session {sid}")
    (out / "report.html").write_text(client.report(sid))
    print(f"saved {out}/mesh.ply, holes.json, trajectory.txt, picture.png, report.html")


if __name__ == "__main__":
    sys.exit(stream_main())
