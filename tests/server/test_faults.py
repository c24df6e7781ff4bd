"""Every client served, every fault visible (docs/reliability.md, "Faults and limits"): one stream
per session, downloads that do not re-encode, hosts and origins, bounded headers, wrong tokens,
the data directory, broken snapshots and restores, against a real colde-serve on loopback."""

import json
import shutil
import signal
import socket
import subprocess
import time

import httpx
import pytest
from serving import AUTH, BIN, TOKEN, Server, free_port
from test_robustness import close_code, frame, jpeg, next_message, open_session, stream
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect


@pytest.fixture(scope="module")
def server(tiny_model, tmp_path_factory):
    s = Server(tiny_model, tmp_path_factory.mktemp("faults"), max_sessions=3)
    yield s
    s.stop()


def test_a_second_socket_takes_the_stream_over_and_the_first_is_told(server):
    sid = open_session(server)
    first = stream(server, sid)
    first.send(jpeg(frame(1)))
    assert next_message(first)["index"] == 0
    with stream(server, sid) as second:
        error = next_message(first, "error", timeout=10)
        assert "took this session's stream over" in error["error"]
        assert close_code(first) == 4409
        for i in range(3):  # the new socket gets every answer of its own frames, in order
            second.send(jpeg(frame(10 + i)))
        assert [next_message(second)["index"] for _ in range(3)] == [1, 2, 3]
        second.send(json.dumps({"type": "end"}))
        end = next_message(second, "end")
        assert end["frames"] == 4
    state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
    assert state["stream_takeovers"] == 1 and state["frames"]["received"] == 4
    metrics = httpx.get(server.url + "/metrics", headers=AUTH).text
    assert "colde_stream_takeovers_total 1" in metrics


def test_a_mesh_version_is_encoded_once_however_often_it_is_downloaded(server):
    sid = open_session(server)
    with stream(server, sid) as ws:
        for i in range(4):
            ws.send(jpeg(frame(20 + i)))
        ws.send(json.dumps({"type": "end"}))
        next_message(ws, "end")
    t0 = time.monotonic()
    bodies = [httpx.get(server.url + f"/v1/sessions/{sid}/mesh?format=obj", headers=AUTH) for _ in range(3)]
    assert all(r.status_code == 200 for r in bodies) and len({r.content for r in bodies}) == 1
    assert time.monotonic() - t0 >= 1.9  # the same version again: at most once a second per client
    tag = bodies[0].headers["ETag"]
    again = httpx.get(server.url + f"/v1/sessions/{sid}/mesh?format=obj", headers={**AUTH, "If-None-Match": tag})
    assert again.status_code == 304 and again.content == b"" and again.headers["ETag"] == tag
    ply = httpx.get(server.url + f"/mesh?session={sid}", headers=AUTH)
    assert ply.status_code == 200 and ply.content.startswith(b"ply")
    state = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
    assert state["mesh"]["encoded"] == 2  # one OBJ and one PLY for this mesh version
    assert httpx.get(server.url + "/healthz").json()["status"] == "ok"


def raw_request(port: int, data: bytes, wait: float = 5.0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=wait) as s:
        s.sendall(data)
        chunks = []
        try:
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    break
                chunks.append(chunk)
        except (socket.timeout, ConnectionResetError):
            pass
        return b"".join(chunks)


def test_a_foreign_host_or_origin_is_refused_and_headers_are_bounded(server):
    foreign = httpx.get(server.url + "/healthz", headers={"Host": "evil.example"})
    assert foreign.status_code == 421 and "evil.example" in foreign.json()["detail"]
    assert httpx.get(server.url + "/healthz", headers={"Host": f"localhost:{server.port}"}).status_code == 200
    sid = open_session(server)
    url = server.url.replace("http", "ws") + f"/v1/sessions/{sid}/stream"
    with pytest.raises(Exception) as refused:  # the handshake itself is refused: 403
        connect(url, additional_headers={**AUTH, "Origin": "http://evil.example"}, open_timeout=10)
    assert "403" in str(refused.value)
    with connect(url, additional_headers={**AUTH, "Origin": server.url}, open_timeout=10, compression="deflate") as ws:
        assert ws.protocol.extensions == []  # permessage-deflate offered, not taken: nothing is inflated
        ws.send(jpeg(frame(3)))
        assert next_message(ws)["status"] in ("tracked", "lost")
    huge = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * 100_000 + b"\r\n\r\n"
    answer = raw_request(server.port, huge)
    assert answer == b"" or answer.split(b"\r\n", 1)[0].split()[1] in (b"400", b"413", b"431")  # never served


def test_a_client_that_sends_its_headers_slowly_is_closed(tiny_model, tmp_path):
    s = Server(tiny_model, tmp_path, header_timeout=1.0)
    try:
        with socket.create_connection(("127.0.0.1", s.port), timeout=10) as conn:
            conn.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # and nothing more
            t0 = time.monotonic()
            assert conn.recv(100) == b""  # closed by the server
            assert time.monotonic() - t0 < 5.0
        assert httpx.get(s.url + "/healthz").status_code == 200
    finally:
        s.stop()


def test_wrong_tokens_are_throttled_with_retry_after(tiny_model, tmp_path):
    s = Server(tiny_model, tmp_path)
    try:
        codes = [
            httpx.get(s.url + "/v1/sessions", headers={"Authorization": "Bearer no"}).status_code for _ in range(25)
        ]
        assert codes[:20] == [401] * 20 and codes[-1] == 429
        throttled = httpx.get(s.url + "/v1/sessions", headers={"Authorization": "Bearer no"})
        assert throttled.status_code == 429 and int(throttled.headers["Retry-After"]) >= 1
        assert httpx.get(s.url + "/healthz").status_code == 200  # health needs no token
        time.sleep(0.2)
        log = open(s.log.name).read()
        assert '"event": "token_throttled"' in log and TOKEN not in log
    finally:
        s.stop()


def serve_process(model, data_dir, *flags):
    port = free_port()
    args = [str(BIN / "colde-serve"), "--model", str(model), "--port", str(port), "--data-dir", str(data_dir), *flags]
    return subprocess.run(args, capture_output=True, text=True, timeout=60)


def test_a_data_dir_that_cannot_be_written_stops_the_start(tiny_model, tmp_path):
    blocked = tmp_path / "a-file"
    blocked.write_text("a file, not a folder: nothing can be made under it, even by root")
    done = serve_process(tiny_model, blocked / "data")
    assert done.returncode == 2 and "cannot write there" in done.stderr


def test_a_data_dir_without_the_free_space_stops_the_start(tiny_model, tmp_path):
    done = serve_process(tiny_model, tmp_path / "data", "--min-free-mb", str(10**12))
    assert done.returncode == 2 and "free, under the" in done.stderr


def test_a_failed_snapshot_is_counted_shown_and_the_end_still_answered(tiny_model, tmp_path):
    (tmp_path / "data").mkdir()
    s = Server(tiny_model, tmp_path / "data")
    try:
        sid = open_session(s)
        folder = tmp_path / "data" / "sessions" / sid
        with stream(s, sid) as ws:
            ws.send(jpeg(frame(5)))
            next_message(ws)
            for _ in range(100):  # a snapshot due meanwhile may make the folder again: until it sticks
                shutil.rmtree(folder, ignore_errors=True)
                try:
                    folder.write_text("not a folder")  # every write under it now fails, as on a full disk
                    break
                except IsADirectoryError:
                    continue
            ws.send(json.dumps({"type": "end"}))
            end = next_message(ws, "end", timeout=60)
            assert end["frames"] == 1
        health = httpx.get(s.url + "/healthz").json()
        assert health["status"] == "degraded" and health["faults"][0]["session"] == sid
        state = httpx.get(s.url + f"/v1/sessions/{sid}", headers=AUTH).json()
        assert state["snapshot"]["ok"] is False and state["snapshot"]["failures"] >= 1
        metrics = httpx.get(s.url + "/metrics", headers=AUTH).text
        failures = [line for line in metrics.splitlines() if line.startswith("colde_snapshot_failures_total")]
        assert failures and int(failures[0].split()[1]) >= 1
    finally:
        s.stop()
    leftovers = [p.name for p in (tmp_path / "data" / "sessions").rglob("*.tmp*")]
    assert leftovers == []


def test_a_broken_snapshot_is_logged_and_set_aside_and_bad_counts_are_refused(tiny_model, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    s = Server(tiny_model, data)
    try:
        ids = [open_session(s) for _ in range(3)]
        for sid in ids:
            with stream(s, sid) as ws:
                ws.send(jpeg(frame(7)))
                ws.send(json.dumps({"type": "end"}))
                next_message(ws, "end")
    finally:
        s.stop()
    broken, missing, negative = (data / "sessions" / sid for sid in ids)
    (broken / "session.json").write_text("{not json")
    (missing / "state.npz").unlink()
    meta = json.loads((negative / "session.json").read_text())
    meta["counts"]["received"] = -5
    (negative / "session.json").write_text(json.dumps(meta))
    s = Server(tiny_model, data)
    try:
        listed = {x["session_id"] for x in httpx.get(s.url + "/v1/sessions", headers=AUTH).json()["sessions"]}
        assert not listed & set(ids)
        log = open(s.log.name).read()
        for sid in ids:
            assert f'"event": "restore_failed", "session": "{sid}"' in log
            assert any(p.name.startswith(sid + ".broken-") for p in (data / "sessions").iterdir())
        assert "counts must be whole numbers" in log
    finally:
        s.stop()


def test_a_restored_session_says_restoring_until_its_mesh_is_back(tiny_model, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    s = Server(tiny_model, data)
    try:
        sid = open_session(s)
        with stream(s, sid) as ws:
            for i in range(4):
                ws.send(jpeg(frame(30 + i)))
            ws.send(json.dumps({"type": "end"}))
            next_message(ws, "end")
        triangles = httpx.get(s.url + f"/v1/sessions/{sid}", headers=AUTH).json()["mesh"]["triangles"]
    finally:
        s.stop()
    s = Server(tiny_model, data)
    try:
        seen, deadline = [], time.time() + 60
        while time.time() < deadline:
            r = httpx.get(s.url + f"/v1/sessions/{sid}/holes", headers=AUTH)
            seen.append(r.status_code)
            if r.status_code == 200:
                break
            assert r.status_code == 503 and "restoring" in r.json()["detail"] and r.headers["Retry-After"]
            time.sleep(0.05)
        assert seen[-1] == 200
        state = httpx.get(s.url + f"/v1/sessions/{sid}", headers=AUTH).json()
        assert state["restoring"] is False and state["mesh"]["triangles"] == triangles
    finally:
        s.stop()


def test_sigterm_answers_every_frame_it_accepted(tiny_model, tmp_path):
    s = Server(tiny_model, tmp_path)
    sid = open_session(s)
    answers = []
    try:
        with stream(s, sid) as ws:
            for i in range(6):
                ws.send(jpeg(frame(40 + i)))
            deadline = time.time() + 30  # every frame accepted (counted as received), most not answered yet
            while httpx.get(s.url + f"/v1/sessions/{sid}", headers=AUTH).json()["frames"]["received"] < 6:
                assert time.time() < deadline
                time.sleep(0.01)
            s.proc.send_signal(signal.SIGTERM)
            try:
                while True:
                    m = json.loads(ws.recv(timeout=60))
                    if m["type"] == "frame":
                        answers.append(m["index"])
            except ConnectionClosed as e:
                assert e.rcvd is None or e.rcvd.code in (1012, 1001, 1000)
        assert answers == list(range(6))
    finally:
        s.proc.wait(timeout=60)
        s.log.close()


def test_a_session_whose_first_snapshot_fails_is_refused_in_json_and_not_kept(tiny_model, tmp_path):
    """--data-dir that stops taking writes after the start: POST answers 503 with a JSON reason and
    keeps no session, so the server's session limit is not used up by sessions nobody was given."""
    (tmp_path / "data").mkdir()
    s = Server(tiny_model, tmp_path / "data", max_sessions=2)
    try:
        shutil.rmtree(tmp_path / "data" / "sessions")
        (tmp_path / "data" / "sessions").write_text("not a folder")
        for _ in range(3):  # more tries than the limit: each refused the same way, none kept
            r = httpx.post(s.url + "/v1/sessions", json={}, headers=AUTH)
            assert r.status_code == 503 and "cannot write the session's snapshot" in r.json()["detail"]
        assert httpx.get(s.url + "/v1/sessions", headers=AUTH).json()["sessions"] == []
    finally:
        s.stop()
