"""docs/api.md's examples against a running colde-serve: every field of each example is in the
real answer with a value of the same kind (numbers as numbers, lists as lists, ...)."""

import json
import re
from pathlib import Path

import cv2
import httpx
import pytest
from serving import AUTH, Server
from websockets.sync.client import connect

from colde_core.camera import camera_to_json
from colde_core.readers import open_sequence

DOC = Path(__file__).resolve().parents[2] / "docs" / "api.md"


def examples() -> dict[str, dict]:
    found = re.findall(r"```json example=(\w+)\n(.*?)\n```", DOC.read_text(), re.S)
    return {name: json.loads(body) for name, body in found}


def same_shape(example, real, where="") -> list[str]:
    """Where ``real`` lacks a field of ``example`` or has another kind of value there."""
    kind = lambda v: "number" if isinstance(v, (int, float)) and not isinstance(v, bool) else type(v).__name__
    if isinstance(example, dict):
        if not isinstance(real, dict):
            return [f"{where}: expected an object, got {kind(real)}"]
        out = []
        for key, value in example.items():
            if key not in real:
                out.append(f"{where}.{key}: missing")
            elif value is not None and real[key] is not None:
                out += same_shape(value, real[key], f"{where}.{key}")
        return out
    if isinstance(example, list):
        if not isinstance(real, list):
            return [f"{where}: expected a list, got {kind(real)}"]
        return same_shape(example[0], real[0], f"{where}[0]") if example and real else []
    return [] if kind(example) == kind(real) else [f"{where}: expected {kind(example)}, got {kind(real)}"]


def holes_message(seq) -> dict:
    """The untrained test model finds no holes: the same message ({"type": "holes",
    **report.to_json()}, as the server builds it) from the hole finder on a tube with a patch missing."""
    import numpy as np

    from fusion.config import HoleConfig
    from fusion.holes import HoleFinder

    poses = np.repeat(np.eye(4)[None], 60, 0)
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    poses[:, 2, 3] = -np.linspace(0, 120, 60)
    S, A = np.meshgrid(np.arange(0, 120, 0.4), np.radians(np.arange(0, 360, 1.0)), indexing="ij")
    keep = ~((S >= 60) & (S <= 80) & (np.degrees(A) >= 60) & (np.degrees(A) <= 120))
    pts = np.stack([20 * np.cos(A[keep]), 20 * np.sin(A[keep]), -S[keep]], 1)
    report = HoleFinder(HoleConfig(), scale=20.0).find(
        pts, wall_area=2 * np.pi * 20 * 120, poses=poses, frames=np.arange(60)
    )
    return {"type": "holes", **report.to_json()}


@pytest.fixture(scope="module")
def answers(tiny_model, phantom_seq, tmp_path_factory):
    seq = open_sequence(phantom_seq[0])
    server = Server(tiny_model, tmp_path_factory.mktemp("api"))
    try:
        out = {"healthz": httpx.get(server.url + "/healthz").json()}
        out["create"] = httpx.post(
            server.url + "/v1/sessions", json={"camera": camera_to_json(seq.intrinsics)}, headers=AUTH
        ).json()
        sid = out["create"]["session_id"]
        with connect(server.url.replace("http", "ws") + out["create"]["stream"], additional_headers=AUTH) as ws:
            messages = []
            for i in range(len(seq)):
                ws.send(cv2.imencode(".jpg", cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR))[1].tobytes())
            ws.send(json.dumps({"type": "start"}))
            ws.send(json.dumps({"type": "end"}))
            while not messages or messages[-1]["type"] != "end":
                messages.append(json.loads(ws.recv(timeout=120)))
        out["frame"] = next(m for m in messages if m["type"] == "frame" and m["status"] == "tracked")
        out["error"] = next(m for m in messages if m["type"] == "error")
        out["holes"] = next((m for m in messages if m["type"] == "holes" and m["holes"]), None) or holes_message(seq)
        out["state"] = httpx.get(server.url + f"/v1/sessions/{sid}", headers=AUTH).json()
        out["report"] = httpx.get(server.url + f"/v1/sessions/{sid}/report.json", headers=AUTH, timeout=30).json()
        yield out
    finally:
        server.stop()


@pytest.mark.parametrize("name", sorted(examples()))
def test_each_example_matches_the_running_server(answers, name):
    real = answers[name]
    if name == "holes":
        assert real["holes"], "a holes example needs a report with holes"
    assert same_shape(examples()[name], real) == []


def test_the_doc_has_the_examples_this_test_knows():
    assert set(examples()) == {"create", "frame", "holes", "error", "state", "healthz", "report"}
