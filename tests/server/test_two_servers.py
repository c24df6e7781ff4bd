"""Two colde-serve processes behind a real nginx (Debian's), sharing one --data-dir: a session
whose server is killed goes on on the other (docker/nginx.conf; loopback only)."""

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import cv2
import httpx
import pytest
from serving import AUTH, Server, free_port
from websockets.sync.client import connect

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
pytestmark = pytest.mark.skipif(NGINX is None, reason="nginx is not installed (scripts/install.sh dev installs it)")
CONF = Path(__file__).resolve().parents[2] / "docker" / "nginx.conf"


@pytest.fixture
def cluster(tiny_model, tmp_path):
    data = tmp_path / "shared"
    data.mkdir()
    a = Server(tiny_model, data, server_name="a")
    b = Server(tiny_model, data, server_name="b")
    prefix = tmp_path / "nginx"
    prefix.mkdir()
    port = free_port()
    conf = (
        CONF.read_text()
        .replace("@LISTEN@", f"127.0.0.1:{port}")
        .replace("@A@", f"127.0.0.1:{a.port}")
        .replace("@B@", f"127.0.0.1:{b.port}")
        .replace("@PREFIX@", str(prefix))
    )
    (prefix / "nginx.conf").write_text(conf)
    proc = subprocess.Popen(
        [NGINX, "-p", str(prefix), "-c", str(prefix / "nginx.conf"), "-g", "daemon off;"], stderr=subprocess.PIPE
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(100):
        try:
            httpx.get(url + "/healthz", timeout=1)
            break
        except httpx.HTTPError:
            time.sleep(0.1)
    yield url, {"a": a, "b": b}
    proc.send_signal(signal.SIGQUIT)
    proc.wait(timeout=10)
    for s in (a, b):
        s.stop()


def stream(url, sid, frames, end=False, gap_s=0.0):
    answers = []
    with connect(url.replace("http", "ws") + f"/v1/sessions/{sid}/stream", additional_headers=AUTH) as ws:
        for f in frames:
            ws.send(f)
            time.sleep(gap_s)
        if end:
            ws.send(json.dumps({"type": "end"}))
        while sum(m["type"] == "frame" for m in answers) < len(frames) or (end and answers[-1]["type"] != "end"):
            answers.append(json.loads(ws.recv(timeout=120)))
    return [m for m in answers if m["type"] == "frame"]


def test_a_session_whose_server_dies_goes_on_on_the_other(cluster, phantom_seq):
    url, servers = cluster
    seq = open_sequence(phantom_seq[0])
    frames = [cv2.imencode(".jpg", cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR))[1].tobytes() for i in range(len(seq))]
    sid = httpx.post(url + "/v1/sessions", json={"camera": camera_to_json(seq.intrinsics)}, headers=AUTH).json()[
        "session_id"
    ]
    owner, other = sid[0], "b" if sid[0] == "a" else "a"
    first = stream(url, sid, frames[:15])
    assert [m["index"] for m in first] == list(range(15))
    time.sleep(1.5)  # the owner snapshots every 0.5 s (tests/server/serving.py)
    servers[owner].proc.send_signal(signal.SIGKILL)
    servers[owner].proc.wait()
    state = httpx.get(url + f"/v1/sessions/{sid}", headers=AUTH).json()  # nginx falls back to the other server
    assert state["frames"]["received"] == 15  # taken over from the shared snapshot, nothing lost
    rest = stream(url, sid, frames[15:], end=True, gap_s=0.05)  # 20 fps: the other server maps them
    assert [m["index"] for m in rest] == list(range(15, len(frames)))
    assert all(m["status"] in ("tracked", "lost", "dropped") for m in rest)  # a slow CPU may drop some
    assert sum(m["status"] == "tracked" for m in rest) >= 2
    final = httpx.get(url + f"/v1/sessions/{sid}", headers=AUTH).json()
    assert final["frames"]["received"] == len(frames)
    log = Path(servers[other].log.name).read_text()
    assert "session_taken_over" in log
    assert (
        json.loads((Path(servers[other].log.name).parent / "sessions" / sid / "session.json").read_text())["owner"]
        == other
    )
    # the survivor answers for the dead server's sessions, and its own new ones are routed to it
    new = httpx.post(url + "/v1/sessions", json={}, headers=AUTH).json()["session_id"]
    assert new.startswith(other + "-")
    assert httpx.get(url + f"/mesh?session={sid}", headers=AUTH).status_code == 200
