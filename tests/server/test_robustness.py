"""What clients may send, against a real colde-serve on loopback: every row is one input or
fault, and after each the same session still answers a good frame (docs/reliability.md)."""

import json
import struct
import time
import zlib

import cv2
import httpx
import numpy as np
import pytest
from serving import AUTH, TOKEN, Server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

http = httpx.Client(timeout=60.0)
"""Every request here waits up to a minute: these tests check what is answered, not how fast (a
session's creation took over httpx's default 5 s on a 2-core machine with other jobs running)."""

W, H = 96, 64  # the tiny model's input: the default camera of a session created without one


@pytest.fixture(scope="module")
def server(tiny_model, tmp_path_factory):
    data = tmp_path_factory.mktemp("robust")
    s = Server(tiny_model, data, max_sessions=3)
    yield s
    s.stop()


def frame(seed=0, size=(W, H)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(40, 220, (8, 12, 3), dtype=np.uint8), size, interpolation=cv2.INTER_LINEAR)
    return img


def jpeg(img, *flags) -> bytes:
    return cv2.imencode(".jpg", img, list(flags))[1].tobytes()


def png(img) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def png_claiming(width: int, height: int) -> bytes:
    """A small, valid-looking PNG whose header says width x height (a decompression bomb)."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    body = zlib.compress(b"\x00" * 200000)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def open_session(server) -> str:
    r = http.post(server.url + "/v1/sessions", json={}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def stream(server, sid):
    return connect(
        server.url.replace("http", "ws") + f"/v1/sessions/{sid}/stream", additional_headers=AUTH, max_size=None
    )


def next_message(ws, kind="frame", timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        m = json.loads(ws.recv(timeout=timeout))
        if m["type"] == kind:
            return m
    raise TimeoutError(kind)


def close_code(ws) -> int:
    """The code the server closes ``ws`` with (the messages before it are read and dropped)."""
    with pytest.raises(ConnectionClosed) as closed:
        for _ in range(10):
            ws.recv(timeout=10)
    return closed.value.rcvd.code


BAD_FRAMES = {
    "empty message": (b"", "empty message"),
    "random bytes": (np.random.default_rng(1).bytes(5000), "not a JPEG or PNG"),
    "one byte": (b"\xff", "not a JPEG or PNG"),
    "JPEG header only": (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", "JPEG"),
    "truncated JPEG": (jpeg(frame())[:300], "JPEG"),
    "PNG header only": (png(frame())[:20], "PNG"),
    "corrupted PNG": (png(frame())[:60] + bytes(400), "PNG"),
    "bomb: PNG claiming 30000 x 30000": (png_claiming(30000, 30000), "larger than 4096"),
    "frame of another aspect ratio": (jpeg(frame(size=(64, 64))), "aspect"),
    "GIF": (b"GIF89a" + bytes(100), "not a JPEG or PNG"),
}


@pytest.mark.parametrize("name", list(BAD_FRAMES))
def test_a_bad_frame_is_rejected_with_a_reason_and_the_session_goes_on(server, name):
    data, reason = BAD_FRAMES[name]
    sid = open_session(server)
    with stream(server, sid) as ws:
        t0 = time.perf_counter()
        ws.send(data)
        m = next_message(ws)
        elapsed = time.perf_counter() - t0
        assert m["index"] == 0 and m["status"] == "rejected" and reason in m["error"], m
        ws.send(jpeg(frame(2)))
        good = next_message(ws)
        assert good["index"] == 1 and good["status"] in ("tracked", "lost"), good
    if "bomb" in name:
        assert elapsed < 2.0  # refused from the header, not after decoding 2.7 GB of pixels
    http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)


def pillow_bytes(kind: str) -> bytes:
    """A CMYK JPEG or an animated PNG (two frames): formats OpenCV does not write."""
    import io

    from PIL import Image

    img = Image.fromarray(cv2.cvtColor(frame(), cv2.COLOR_BGR2RGB))
    out = io.BytesIO()
    if kind == "cmyk":
        img.convert("CMYK").save(out, "JPEG")
    else:
        img.save(out, "PNG", save_all=True, append_images=[Image.fromarray(cv2.cvtColor(frame(9), cv2.COLOR_BGR2RGB))])
        assert b"acTL" in out.getvalue()
    return out.getvalue()


GOOD_FORMATS = {
    "gray PNG": png(cv2.cvtColor(frame(), cv2.COLOR_BGR2GRAY)),
    "16-bit PNG": png(frame().astype(np.uint16) * 257),
    "PNG with alpha": png(cv2.cvtColor(frame(), cv2.COLOR_BGR2BGRA)),
    "progressive JPEG": jpeg(frame(), cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
    "gray JPEG": jpeg(cv2.cvtColor(frame(), cv2.COLOR_BGR2GRAY)),
    "CMYK JPEG": pillow_bytes("cmyk"),
    "animated PNG (its first frame)": pillow_bytes("apng"),
    "twice the camera's size": jpeg(frame(size=(2 * W, 2 * H))),
    "half the camera's size": jpeg(frame(size=(W // 2, H // 2))),
}


@pytest.mark.parametrize("name", list(GOOD_FORMATS))
def test_every_decodable_format_is_processed(server, name):
    sid = open_session(server)
    with stream(server, sid) as ws:
        ws.send(GOOD_FORMATS[name])
        m = next_message(ws)
        assert m["status"] in ("tracked", "lost"), m
    state = http.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
    if "size" in name:
        assert state["resized_from"] is not None and state["resized_from"] != [W, H]
    http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)


def test_bad_frames_to_one_session_leave_another_unaffected(server):
    victim, bystander = open_session(server), open_session(server)
    with stream(server, victim) as bad, stream(server, bystander) as good:
        for k, (data, _) in enumerate(BAD_FRAMES.values()):
            bad.send(data)
            good.send(jpeg(frame(20 + k)))
            assert next_message(bad)["status"] == "rejected"
            m = next_message(good)
            assert m["index"] == k and m["status"] in ("tracked", "lost"), m
    for sid in (victim, bystander):
        http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)


K = [[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]


def camera(**change):
    body = {"width": W, "height": H, "K": [row[:] for row in K], "distortion": None}
    for key, value in change.items():
        if key in ("fx", "cx"):
            body["K"][0][0 if key == "fx" else 2] = value
        else:
            body[key] = value
    return body


BAD_CAMERAS = {
    "cx NaN": (camera(cx=float("nan")), "finite"),
    "fx Infinity": (camera(fx=float("inf")), "finite"),
    "fx 1e-300": (camera(fx=1e-300), "field of view"),
    "cx outside the image": (camera(cx=500.0), "principal point"),
    "width Infinity": (camera(width=float("inf")), "width"),
    "width true": (camera(width=True), "whole number"),
    "width 288.9": (camera(width=288.9), "whole number"),
    "width 10000": (camera(width=10000, height=10000), "4096"),
    "width 100000": (camera(width=100000), "4096"),
    "coeffs not a list": (camera(distortion={"model": "opencv", "coeffs": 0.1}), "distortion"),
    "coeffs of the wrong count": (camera(distortion={"model": "opencv", "coeffs": [0.1, 0.2, 0.3]}), "distortion"),
    "coeffs not numbers": (camera(distortion={"model": "opencv", "coeffs": ["a", 0, 0, 0]}), "coeffs[0]"),
    "unknown distortion model": (camera(distortion={"model": "kb", "coeffs": [0, 0, 0, 0]}), "distortion"),
    "K not 3x3": (camera(K=[[1, 2], [3, 4]]), "camera.K"),
    "unknown field": (camera(fps=30), "unknown field"),
    "mask as a file path": (camera(mask={"png": "/etc/passwd"}), "mask.png"),
    "mask PNG of another size": (
        camera(mask={"png": __import__("base64").b64encode(png(np.full((10, 10), 255, np.uint8))).decode()}),
        "expected a 96x64 PNG",
    ),
    "mask of two forms": (camera(mask={"circle": [40, 30, 20], "png": ""}), "mask"),
    "mask circle outside": (camera(mask={"circle": [1000, 10, 5]}), "does not fit"),
    "camera not an object": ([1, 2, 3], "camera"),
}


@pytest.mark.parametrize("name", list(BAD_CAMERAS))
def test_a_bad_camera_is_a_422_naming_the_field(server, name):
    body, needle = BAD_CAMERAS[name]
    text = json.dumps({"camera": body})  # allow_nan: NaN and Infinity go as JSON extensions
    r = http.post(server.url + "/v1/sessions", content=text, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, (r.status_code, r.text)
    assert needle in r.json()["detail"], r.json()


def test_a_field_of_view_mask_is_kept_by_the_session(server):
    import base64

    pixels = np.zeros((H, W), np.uint8)
    cv2.circle(pixels, (W // 2, H // 2), 30, 255, -1)
    for mask in ({"circle": [47.5, 31.5, 30.0]}, {"png": base64.b64encode(png(pixels)).decode()}):
        r = http.post(server.url + "/v1/sessions", json={"camera": camera(mask=mask)}, headers=AUTH)
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        assert http.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()["camera"]["mask"] == mask
        http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)


def test_a_camera_over_the_memory_budget_is_refused(tiny_model, tmp_path):
    s = Server(tiny_model, tmp_path, session_memory_mb=50)
    try:
        r = http.post(
            s.url + "/v1/sessions",
            json={
                "camera": {
                    "width": 4000,
                    "height": 4000,
                    "K": [[2000, 0, 2000], [0, 2000, 2000], [0, 0, 1]],
                    "distortion": {"model": "opencv", "coeffs": [0.1, 0, 0, 0]},
                }
            },
            headers=AUTH,
        )
        assert r.status_code == 422 and "MB" in r.json()["detail"] and "budget" in r.json()["detail"]
    finally:
        s.stop()


def test_a_body_over_the_limit_is_413(server):
    r = http.post(
        server.url + "/v1/sessions",
        content=b"{" + b" " * 70000 + b"}",
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert r.status_code == 413


TEXTS = {
    "nested 100 000 deep": ("[" * 100000 + "]" * 100000, "limit"),
    "nested 2000 deep, within the size limit": ("[" * 2000 + "]" * 2000, "nested"),
    "not JSON": ("hello", "not JSON"),
    "JSON of another type": ('{"type": "start"}', "unknown message type"),
    "a JSON list": ("[1, 2]", "unknown message type"),
    "over the text limit": ('{"type": "end", "pad": "' + "x" * 5000 + '"}', "limit"),
}


@pytest.mark.parametrize("name", list(TEXTS))
def test_a_bad_text_message_is_an_error_and_the_connection_stays(server, name):
    text, needle = TEXTS[name]
    sid = open_session(server)
    with stream(server, sid) as ws:
        ws.send(text)
        m = next_message(ws, "error")
        assert needle in m["error"], m
        ws.send(jpeg(frame(3)))
        assert next_message(ws)["status"] in ("tracked", "lost")
        ws.send(json.dumps({"type": "end"}))
        assert next_message(ws, "end")["frames"] == 1
    http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH)


def test_delete_while_streaming_closes_the_socket_with_4404(server):
    sid = open_session(server)
    with stream(server, sid) as ws:
        ws.send(jpeg(frame(4)))
        next_message(ws)
        assert http.delete(server.url + f"/v1/sessions/{sid}", headers=AUTH).status_code == 204
        error = next_message(ws, "error", timeout=10)
        assert "deleted" in error["error"]
        assert close_code(ws) == 4404


def test_docs_schema_and_metrics_need_the_token_and_health_shows_no_path(server, tiny_model):
    for route in ("/docs", "/openapi.json", "/metrics"):
        assert http.get(server.url + route).status_code == 401
        assert http.get(server.url + route, headers=AUTH).status_code == 200
    health = http.get(server.url + "/healthz").text
    assert str(tiny_model) not in health and "/" not in json.loads(health)["model"]
    assert (
        "access-control-allow-origin"
        not in httpx.options(
            server.url + "/v1/sessions",
            headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"},
        ).headers
    )


def test_the_token_never_reaches_a_log_line(server):
    sid = open_session(server)
    url = server.url.replace("http", "ws") + f"/v1/sessions/{sid}/stream?token={TOKEN}"
    with connect(url) as ws:
        ws.send(jpeg(frame(5)))
        next_message(ws)
    http.get(server.url + f"/v1/sessions/{sid}?token={TOKEN}", headers=AUTH)
    time.sleep(0.5)
    log = open(server.log.name).read()
    assert "stream?token=***" in log  # the request was logged ...
    assert TOKEN not in log  # ... without the secret
