"""The real service: colde-serve (uvicorn) on loopback, driven by real HTTP and websocket clients."""

import json
import os
import subprocess
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from serving import AUTH, BIN, TOKEN, Server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence


@pytest.fixture
def served(tiny_model, tmp_path):
    servers = []

    (tmp_path / "data").mkdir()

    def start(**flags):
        s = Server(tiny_model, tmp_path / "data", **flags)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.stop()


def jpeg(rgb) -> bytes:
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def ws_url(server, sid, token=TOKEN):
    return server.url.replace("http", "ws") + f"/v1/sessions/{sid}/stream" + (f"?token={token}" if token else "")


def collect(ws, until_frames: int, messages: list, timeout=120):
    """Read messages until ``until_frames`` frame messages arrived in total."""
    deadline = time.time() + timeout
    while sum(m["type"] == "frame" for m in messages) < until_frames and time.time() < deadline:
        messages.append(json.loads(ws.recv(timeout=timeout)))


def test_auth_and_bad_requests(served):
    server = served(max_sessions=2)
    health = httpx.get(server.url + "/healthz").json()
    assert health["status"] == "ok"
    # the runtime actually chosen is reported: OpenVINO on this CPU (installed with the base deps)
    from colde_core.inference import available_providers

    assert health["providers"][0] == next(
        p
        for p in (
            "TensorrtExecutionProvider",
            "CUDAExecutionProvider",
            "OpenVINOExecutionProvider",
            "OpenVINO",
            "CPUExecutionProvider",
        )
        if p in available_providers()
    )
    assert health["inference_precision"] in ("fp32", "bf16", "int8") and health["fallbacks"] == {}
    assert httpx.post(server.url + "/v1/sessions", json={}).status_code == 401
    assert httpx.post(server.url + "/v1/sessions", json={}, headers={"Authorization": "Bearer nope"}).status_code == 401
    bad = httpx.post(server.url + "/v1/sessions", json={"camera": {"width": 10, "height": 10}}, headers=AUTH)
    assert bad.status_code == 422 and "camera.K" in bad.json()["detail"]
    assert httpx.get(server.url + "/v1/sessions/nope", headers=AUTH).status_code == 404
    a = httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH)
    assert a.status_code == 201 and a.json()["stream"] == f"/v1/sessions/{a.json()['session_id']}/stream"
    assert httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH).status_code == 201
    full = httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH)
    assert full.status_code == 503 and "limit of 2" in full.json()["detail"]
    sid = a.json()["session_id"]
    with connect(ws_url(server, sid, token=None)) as ws:
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
    assert closed.value.rcvd.code == 1008
    assert httpx.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 204
    assert httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 404
    assert httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH).status_code == 201  # a slot is free again


def test_stream_with_bad_input_a_reconnect_and_a_restart(served, phantom_seq, tmp_path):
    import open3d as o3d
    import trimesh

    seq = open_sequence(phantom_seq[0])
    frames = [jpeg(seq[i].rgb) for i in range(len(seq))]
    server = served(queue_frames=64, max_frame_bytes=200_000)
    sid = httpx.post(server.url + "/v1/sessions", json={"camera": camera_to_json(seq.intrinsics)}, headers=AUTH).json()[
        "session_id"
    ]
    messages: list[dict] = []
    garbage = b"not an image at all"
    wrong_size = cv2.imencode(".png", np.zeros((20, 30, 3), np.uint8) + 100)[1].tobytes()
    too_big = os.urandom(250_000)
    with connect(ws_url(server, sid)) as ws:
        for data in frames[:10]:
            ws.send(data)
        ws.send(garbage)
        ws.send(wrong_size)
        ws.send(too_big)
        ws.send("this is not json")
        ws.send(json.dumps({"type": "dance"}))
        collect(ws, 13, messages)
    # disconnected; the session stays and a new connection continues it
    with connect(ws_url(server, sid)) as ws:
        for data in frames[10:]:
            ws.send(data)
        ws.send(json.dumps({"type": "end"}))
        while not messages or messages[-1]["type"] != "end":
            messages.append(json.loads(ws.recv(timeout=120)))
    frame_msgs = [m for m in messages if m["type"] == "frame"]
    n = len(frames) + 3
    assert [m["index"] for m in frame_msgs] == list(range(n))  # exactly one each, in order
    by_index = {m["index"]: m for m in frame_msgs}
    assert by_index[10]["status"] == "rejected" and "not a JPEG or PNG" in by_index[10]["error"]
    assert by_index[11]["status"] == "rejected" and "30x20" in by_index[11]["error"]
    assert by_index[12]["status"] == "rejected" and "200000-byte limit" in by_index[12]["error"]
    good = [m for m in frame_msgs if m["index"] not in (10, 11, 12)]
    assert all(m["status"] in ("tracked", "lost", "dropped") for m in good)
    tracked = [m for m in good if m["status"] == "tracked"]
    assert len(tracked) >= 10 and all(len(m["T_world_cam"]) == 16 for m in tracked)
    errors = [m["error"] for m in messages if m["type"] == "error"]
    assert any("not JSON" in e for e in errors) and any("unknown message type 'dance'" in e for e in errors)
    assert any(m["type"] == "holes" for m in messages)
    assert messages[-1]["type"] == "end" and messages[-1]["frames"] == n

    state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
    assert state["frames"]["received"] == n and state["frames"]["rejected"] == 3
    ply = httpx.get(server.url + f"/v1/sessions/{sid}/mesh", headers=AUTH).content
    (tmp_path / "m.ply").write_bytes(ply)
    tm = trimesh.load(tmp_path / "m.ply")
    om = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert len(tm.faces) > 100 and len(om.triangles) == len(tm.faces)
    glb = httpx.get(server.url + f"/v1/sessions/{sid}/mesh?format=glb", headers=AUTH)
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    assert httpx.get(server.url + f"/mesh?session={sid}", headers=AUTH).content == ply
    assert httpx.get(server.url + f"/v1/sessions/{sid}/mesh?format=stl", headers=AUTH).status_code == 422
    holes = httpx.get(server.url + f"/v1/sessions/{sid}/holes", headers=AUTH).json()
    assert {"holes", "coverage"} <= set(holes)
    traj = httpx.get(server.url + f"/v1/sessions/{sid}/trajectory", headers=AUTH).text.splitlines()
    assert len(traj) == state["frames"]["tracked"] and all(len(line.split()) == 8 for line in traj)
    metrics = httpx.get(server.url + "/metrics", headers=AUTH).text
    assert f"colde_frames_received_total {n}" in metrics and 'colde_frames_total{status="rejected"} 3' in metrics
    assert 'colde_stage_latency_ms_count{stage="end_to_end"}' in metrics

    # restart on the same data dir: the session, its mesh and trajectory come back
    server.stop()
    again = served()
    restored = httpx.get(again.url + f"/v1/sessions/{sid}", headers=AUTH)
    assert restored.status_code == 200 and restored.json()["frames"]["received"] == n
    assert httpx.get(again.url + f"/v1/sessions/{sid}/trajectory", headers=AUTH).text.splitlines() == traj
    deadline = time.time() + 30
    while (
        time.time() < deadline
        and httpx.get(again.url + f"/v1/sessions/{sid}", headers=AUTH).json()["mesh"]["triangles"] == 0
    ):
        time.sleep(0.5)
    (tmp_path / "m2.ply").write_bytes(httpx.get(again.url + f"/v1/sessions/{sid}/mesh", headers=AUTH).content)
    mesh2 = trimesh.load(tmp_path / "m2.ply")
    assert len(mesh2.faces) == pytest.approx(len(tm.faces), rel=0.05)
    more: list[dict] = []
    with connect(ws_url(again, sid)) as ws:
        ws.send(frames[0])
        collect(ws, 1, more)
    assert [m["index"] for m in more if m["type"] == "frame"] == [n]


def test_colde_stream_client_saves_results(served, phantom_seq, tmp_path):
    server = served()
    out = tmp_path / "out"
    run = subprocess.run(
        [
            BIN / "colde-stream",
            str(phantom_seq[0]),
            "--server",
            server.url,
            "--token",
            TOKEN,
            "--fps",
            "0",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "30 frames" in run.stdout
    for name in ("mesh.ply", "holes.json", "trajectory.txt", "report.html"):
        assert (out / name).stat().st_size > 0
    assert '<section id="holes">' in (out / "report.html").read_text()
    bad = subprocess.run(
        [BIN / "colde-stream", str(phantom_seq[0]), "--server", server.url, "--token", "wrong"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "401" in bad.stderr


def test_idle_sessions_expire(served):
    server = served(idle_timeout=1)
    sid = httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH).json()["session_id"]
    assert httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 200
    deadline = time.time() + 15
    while time.time() < deadline and httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 200:
        time.sleep(0.3)
    assert httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 404
    assert "colde_sessions_active 0" in httpx.get(server.url + "/metrics", headers=AUTH).text


def test_sessions_track_behind_the_answers_unless_the_recon_config_says_otherwise(served, tmp_path):
    """The live default is the offline tracker, run behind the answers (docs/service.md); a config
    file picks another, or the frame path."""
    seen = []
    config = tmp_path / "recon.json"
    config.write_text(json.dumps({"tracker": {"method": "none"}, "deferred": False}))
    for flags in ({}, {"recon_config": config}):
        server = served(**flags)
        sid = httpx.post(server.url + "/v1/sessions", json={}, headers=AUTH).json()["session_id"]
        state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
        seen.append((state["tracker"], state["deferred"]))
        server.stop()
    assert seen == [("frame", True), ("none", False)]


def test_a_paused_stream_has_every_answered_frame_refined_or_passed_over_before_it_ends(tmp_path, phantom_seq):
    """The shipped model, a stream sent as fast as the socket takes it: the depth thread falls
    behind and the last frames are answered from their motion alone. The client then holds the
    stream still for 2 s without ending it: by then every frame answered has been refined or passed
    over (the newest had its depth computed at the pause), so the map reaches the last frame."""
    root = Path(__file__).resolve().parents[2]
    seq = open_sequence(phantom_seq[0])
    frames = [jpeg(seq[i].rgb) for i in range(len(seq))]
    (tmp_path / "data").mkdir()
    server = Server(root / "models" / "colde-phantom", tmp_path / "data", queue_frames=64)
    try:
        body = {"camera": camera_to_json(seq.intrinsics)}
        sid = httpx.post(server.url + "/v1/sessions", json=body, headers=AUTH).json()["session_id"]
        messages: list[dict] = []
        with connect(ws_url(server, sid)) as ws:
            for data in frames:
                ws.send(data)
            collect(ws, len(frames), messages)
            time.sleep(2.0)
            state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
            ws.send(json.dumps({"type": "end"}))
            while messages[-1]["type"] != "end":
                messages.append(json.loads(ws.recv(timeout=120)))
    finally:
        server.stop()
    answered = [m for m in messages if m["type"] == "frame" and m["status"] == "tracked"]
    refiner = state["refiner"]
    assert len(answered) >= 20, [m["status"] for m in messages if m["type"] == "frame"]
    n = len(frames)
    assert refiner["refined"] + refiner["passed_over"] == n, refiner  # 27 of 30 without the pause's depth
    assert refiner["placed_by_map"] == 0  # a forward withdrawal never comes back over its wall


def test_a_withdrawal_that_turns_back_is_placed_by_the_wall_mapped_before_through_the_server(tmp_path):
    """A phantom colon streamed at 20 fps forward to three quarters of the way, back over about
    20 mm of path and forward again, with the shipped model: the live refiner aligns frames of the
    way back to anchors of the map (``colde-reconstruct`` of the same frames places 9), and the
    session state counts them."""
    import asyncio

    from colde_core.phantom import PhantomConfig, simulate
    from server.client import ColdeClient

    root = Path(__file__).resolve().parents[2]
    clip = tmp_path / "colon"
    simulate(PhantomConfig(seed=3000, frames=100, width=160, height=128), clip, progress=False)
    seq = open_sequence(clip)
    order = list(range(0, 76)) + list(range(74, 35, -1)) + list(range(37, 100))
    (tmp_path / "data").mkdir()
    server = Server(root / "models" / "colde-phantom", tmp_path / "data")
    try:
        client = ColdeClient(server.url, TOKEN)
        sid = client.create_session(camera_to_json(seq.intrinsics))["session_id"]
        asyncio.run(client.stream(sid, (jpeg(seq[i].rgb) for i in order), fps=20.0))
        state = client.state(sid)
    finally:
        server.stop()
    assert state["frames"]["received"] == len(order), state["frames"]
    assert state["refiner"]["placed_by_map"] >= 3, state["refiner"]
