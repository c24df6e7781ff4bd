"""The event loop never waits for the map: a route that needs the map's lock (which the refiner
holds for the whole of a frame's odometry and fusion) waits on a thread, and the frames, the
viewer's other requests and /healthz go on. An in-process uvicorn on loopback, so that the test can
hold the lock itself."""

import threading
import time

import httpx
import pytest
import uvicorn
from serving import AUTH, TOKEN, free_port
from test_robustness import frame, jpeg, next_message
from websockets.sync.client import connect

from server.app import create_app
from server.settings import Settings


@pytest.fixture
def app_server(tiny_model, tmp_path):
    settings = Settings(model=str(tiny_model), port=free_port(), token=TOKEN, data_dir=str(tmp_path))
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{settings.port}"
    deadline = time.time() + 60
    while time.time() < deadline and not server.started:
        time.sleep(0.05)
    assert server.started
    yield app, url
    server.should_exit = True
    thread.join(timeout=30)


def test_the_trajectory_waits_for_the_map_off_the_event_loop(app_server):
    app, url = app_server
    sid = httpx.post(url + "/v1/sessions", json={}, headers=AUTH).json()["session_id"]
    with connect(url.replace("http", "ws") + f"/v1/sessions/{sid}/stream", additional_headers=AUTH) as ws:
        ws.send(jpeg(frame(1)))
        assert next_message(ws)["index"] == 0
        recon = app.state.registry.get(sid).recon
        answered = []
        with recon._map_lock:  # as the refiner holds it while it fuses a frame
            waiting = threading.Thread(
                target=lambda: answered.append(httpx.get(url + f"/v1/sessions/{sid}/trajectory", headers=AUTH)),
                daemon=True,
            )
            waiting.start()
            time.sleep(0.3)  # the trajectory request is in, waiting for the lock
            health = httpx.get(url + "/healthz", timeout=10)  # a blocked loop would time out here
            ws.send(jpeg(frame(2)))
            follow = next_message(ws, timeout=10)
            assert health.status_code == 200 and not answered and follow["index"] == 1
        waiting.join(timeout=10)
    assert answered and answered[0].status_code == 200 and answered[0].text.strip()
