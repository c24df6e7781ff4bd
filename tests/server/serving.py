"""A real colde-serve subprocess on a free loopback port, for the service and viewer tests."""

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

BIN = Path(sys.executable).parent
TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, model, data_dir, **flags):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        args = [
            str(BIN / "colde-serve"),
            "--model",
            str(model),
            "--port",
            str(self.port),
            "--data-dir",
            str(data_dir),
            "--token",
            TOKEN,
            "--snapshot-interval",
            "0.5",
        ]
        for k, v in flags.items():
            args += [f"--{k.replace('_', '-')}", str(v)]
        self.log = open(Path(data_dir) / f"server-{self.port}.log", "w")
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("colde-serve did not come up: " + Path(self.log.name).read_text()[-2000:])

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()
