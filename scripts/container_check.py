"""The checks of ``scripts/container_smoke.sh`` against running containers, over real HTTP and websockets.

    python scripts/container_check.py stream URL CLIP OUT          # a session, the clip streamed, results saved
    python scripts/container_check.py restored URL OUT             # after a restart: the same session and holes
    python scripts/container_check.py first URL CLIP OUT FRAMES    # through nginx: a session, its first FRAMES frames
    python scripts/container_check.py failover URL CLIP OUT        # after its owner was killed: the rest, on the other

The token is COLDE_API_TOKEN. Each prints one line of figures; a failed check exits 1 with what was wrong.
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import time
from pathlib import Path

import httpx

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence
from server.client import ColdeClient, encode_frames, save_results


def client(url: str) -> ColdeClient:
    return ColdeClient(url, os.environ.get("COLDE_API_TOKEN"))


def get(url: str, path: str, tries: int = 120) -> httpx.Response:
    """GET with the token; a 503 (a session being restored from the data folder) is asked again."""
    auth = {"Authorization": f"Bearer {os.environ.get('COLDE_API_TOKEN', '')}"}
    for _ in range(tries):
        r = httpx.get(url + path, headers=auth, timeout=120)
        if r.status_code != 503:
            return r
        time.sleep(1)
    return r


def check(ok: bool, what: str) -> None:
    if not ok:
        sys.exit(f"container_check: {what}")


def stream(url: str, clip: str, out: str, first: int | None = None) -> None:
    seq = open_sequence(clip)
    c = client(url)
    sid = c.create_session(camera_to_json(seq.intrinsics))["session_id"]
    frames = list(encode_frames(seq))
    end = asyncio.run(c.stream(sid, frames[:first] if first else frames, fps=20, end=first is None))
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session_id").write_text(sid)
    state = c.state(sid)
    sent = first or len(frames)
    check(state["frames"]["received"] == sent, f"the session received {state['frames']['received']} of {sent}")
    if first:
        print(f"== session {sid}: {sent} frames in through {url}")
        return
    save_results(c, sid, folder)
    holes = json.loads((folder / "holes.json").read_text())
    size = (folder / "mesh.ply").stat().st_size
    check(size > 10_000, f"mesh.ply is only {size} bytes")
    print(
        f"== session {sid}: {len(frames)} frames streamed ({end.get('frames', {})}), mesh.ply {size / 1e6:.1f} MB, "
        f"{len(holes['holes'])} holes, coverage {holes['coverage'].get('fraction')}"
    )


def restored(url: str, out: str) -> None:
    folder = Path(out)
    sid = (folder / "session_id").read_text()
    before = json.loads((folder / "holes.json").read_text())
    r = get(url, f"/v1/sessions/{sid}/holes")
    check(r.status_code == 200, f"/holes after the restart: {r.status_code} {r.text[:200]}")
    after = r.json()
    ids = [h["id"] for h in after["holes"]]
    check(ids == [h["id"] for h in before["holes"]], f"holes {ids} after the restart, {before['holes']} before")
    mesh = get(url, f"/v1/sessions/{sid}/mesh")
    check(mesh.status_code == 200 and len(mesh.content) > 10_000, f"/mesh after the restart: {mesh.status_code}")
    state = get(url, f"/v1/sessions/{sid}").json()
    print(
        f"== restored after the restart: session {sid}, {state['frames']['received']} frames, "
        f"the same {len(ids)} holes, mesh {len(mesh.content) / 1e6:.1f} MB"
    )


def failover(url: str, clip: str, out: str) -> None:
    folder = Path(out)
    sid = (folder / "session_id").read_text()
    before = get(url, f"/v1/sessions/{sid}")
    check(before.status_code == 200, f"nginx gave {before.status_code} for the session after its owner died")
    got = before.json()["frames"]["received"]
    seq = open_sequence(clip)
    frames = list(encode_frames(seq))
    c = client(url)
    asyncio.run(c.stream(sid, frames[got:], fps=20))
    state = get(url, f"/v1/sessions/{sid}").json()
    check(state["frames"]["received"] == len(frames), f"{state['frames']['received']} of {len(frames)} frames in")
    mesh = get(url, f"/mesh?session={sid}")
    check(mesh.status_code == 200, f"/mesh through nginx: {mesh.status_code}")
    new = httpx.post(
        url + "/v1/sessions", json={}, headers={"Authorization": f"Bearer {os.environ.get('COLDE_API_TOKEN', '')}"}
    ).json()["session_id"]
    check(new[0] != sid[0], f"a new session {new} went to the dead server {sid[0]}")
    print(
        f"== failover: session {sid} had {got} frames when its owner died; the other server took it over and "
        f"mapped the rest ({state['frames']['received']} frames, {state['frames'].get('tracked')} tracked); "
        f"new sessions go to {new.split('-')[0]}"
    )


def main() -> None:
    what, args = sys.argv[1], sys.argv[2:]
    if what == "stream":
        stream(*args)
    elif what == "first":
        stream(args[0], args[1], args[2], int(args[3]))
    elif what == "restored":
        restored(*args)
    elif what == "failover":
        failover(*args)
    else:
        sys.exit(f"container_check: unknown check {what!r}")


if __name__ == "__main__":
    main()
