"""Turn the default model's training run into the shipped model folder, with its measurements.

    .venv/bin/python scripts/ship_model.py [--run runs/colde-phantom] [--dest models/colde-phantom] [--camera
    CAMERA_JSON]

1. the run's fp32 model folder (``colde-train`` wrote it at the end of the run);
2. an int8 QDQ copy calibrated on training frames, eight of each clip of ``--calibration``'s
   splits (``exporters/quantize.py``; by default the classic and the randomised training colons);
3. both scored on the phantom test colons with ``colde-eval depth`` (every frame): fp32 on ONNX
   Runtime's CPU provider (the exact reference), int8 on it and on OpenVINO when installed (the
   runtime the service picks by default on an Intel CPU);
4. the accuracy gate: int8 ships only if, on every runtime, its Abs Rel is within 0.005 of fp32
   and its normals' median angle within 1 degree; otherwise fp32 ships;
5. the chosen folder is copied to ``--dest`` with the test metrics, speed and gate in model.json,
   and ``depth_median``: the model's usual median depth on training frames (``fusion`` takes it
   as a session's depth scale before the first frame arrives); ``--depth-power`` adds
   ``depth_power`` (fusion's calibration of the network's depth compression).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]


def evaluate(model: Path, test: list[str], out: Path, provider: str) -> dict:
    subprocess.run(
        [str(BIN / "colde-eval"), "depth", "--model", str(model), *test, "--provider", provider, "--json", str(out)],
        check=True,
    )
    return json.loads(out.read_text())


def typical_depth(model_dir: Path, sequences: list[str], frames: int = 32) -> float:
    """The model's usual median depth on training frames: the service takes it as a session's depth
    scale before the first frame (checked against it), so the map is allocated at session start."""
    import numpy as np

    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence

    model = ModelFolder(model_dir)
    medians = []
    for path in sequences:
        seq = open_sequence(path)
        for i in np.linspace(0, len(seq) - 1, max(1, frames // len(sequences))).astype(int):
            depth, _ = model.predict(seq[int(i)].rgb)
            medians.append(float(np.median(depth)))
    return float(np.median(medians))


def stages_run(log: Path) -> list[dict]:
    """The steps each stage actually ran, from a run's step log (a run may be resumed with another cap)."""
    done: dict[str, int] = {}
    for line in log.read_text().splitlines():
        entry = json.loads(line)
        done[entry["stage"]] = max(done.get(entry["stage"], 0), int(entry["step"]) + 1)
    return [{"name": k, "steps": v} for k, v in done.items()]


def precision_gates(fp32: Path, int8: Path, test: list[str], run: Path) -> tuple[dict, dict, dict]:
    """fp32 on ONNX Runtime's CPU provider, the int8 copy on every runtime here, and the gate:
    int8 within 0.005 Abs Rel and 1 degree of fp32 on each. (fp32 result, int8 results, gate)."""
    from colde_core.evaluate import precision_gate
    from colde_core.inference import OPENVINO, available_providers

    a = evaluate(fp32, test, run / "eval-fp32.json", "CPUExecutionProvider")
    runtimes = ["CPUExecutionProvider"] + ([OPENVINO] if OPENVINO in available_providers() else [])
    gate = {
        "abs_rel_fp32": a["overall"]["abs_rel"],
        "normal_deg_fp32": a["overall"].get("normal_median_deg"),
        "rule": "int8 within 0.005 Abs Rel and 1 degree median normal error of "
        "fp32 (ONNX Runtime CPU), on every runtime",
        "runtimes": {},
    }
    results = {}
    for rt in runtimes:
        b = results[rt] = evaluate(int8, test, run / f"eval-int8-{rt}.json", rt)
        gate["runtimes"][rt] = {
            "abs_rel_int8": b["overall"]["abs_rel"],
            "normal_deg_int8": b["overall"].get("normal_median_deg"),
            **precision_gate(a["overall"], b["overall"]),
        }
    gate["pass"] = all(g["pass"] for g in gate["runtimes"].values())
    return a, results, gate


def write_model_json(dest: Path, run: Path, args, test, train, a, results, result, gate) -> None:
    """The shipped folder's model.json: the stages that ran, the evaluation and the gate, the
    typical depth, and the camera and depth power when given."""
    meta = json.loads((dest / "model.json").read_text())
    log = run / "train_log.jsonl"
    if log.is_file():
        meta["stages_run"] = stages_run(log)
        meta["stages_note"] = (
            "stages[].steps: the step cap of the run's last invocation; stages_run: the steps that ran"
        )
    init_log = Path(meta["init"]).parents[1] / "train_log.jsonl" if meta.get("init") else None
    if (
        init_log is not None and init_log.is_file()
    ):  # a run started from another's weights (--init): that run's schedule first
        meta["init_stages_run"] = stages_run(init_log)
        meta["stages_note"] += "; init_stages_run: the run whose weights it started from (init)"
    meta["evaluation"] = {
        "test_split": test,
        "command": f"colde-eval depth --model {dest} " + " ".join(test),
        "overall": result["overall"],
        "sequences": result["sequences"],
        "speed_ms": result["speed_ms"],
        "providers": result["providers"],
        "fp32_speed_ms": a["speed_ms"],
        "int8_speed_ms": {rt: r["speed_ms"] for rt, r in results.items()},
        "gate": gate,
    }
    meta["depth_median"] = typical_depth(dest, train)
    if args.depth_power is not None:
        meta["depth_power"] = args.depth_power
    if args.camera:
        from colde_core.camera import camera_from_json

        raw = json.loads(Path(args.camera).read_text())
        cam = {
            k: raw[k] for k in ("width", "height", "K", "distortion") if k in raw
        }  # a sequence's camera.json carries more
        camera_from_json(cam)  # a clear error for a bad file before anything is written
        meta["camera"] = cam
    (dest / "model.json").write_text(json.dumps(meta, indent=2))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--run", default="runs/colde-phantom")
    p.add_argument("--dest", default="models/colde-phantom")
    p.add_argument("--data", default="data/phantom")
    p.add_argument(
        "--camera",
        help="a camera.json written to model.json as the default camera (a session that names none gets it); "
        "otherwise the first training clip's, which for randomised styles "
        "is an arbitrary one (e.g. data/phantom/test/seed-3000/camera.json: "
        "the phantom's usual 288 x 224, 110 degrees)",
    )
    p.add_argument(
        "--calibration",
        default="train,train-random",
        help="the --data splits whose frames calibrate the int8 copy's activations, "
        "comma-separated (default %(default)s: "
        "the training data, the randomised renders too; on the classic colons alone the wide-lens clip of colon 2002 "
        "mapped at 1.692 mm against 1.436, docs/model-card.md)",
    )
    p.add_argument(
        "--depth-power",
        type=float,
        help="written to model.json as depth_power (fusion's depth calibration; the shipped model: 1.07)",
    )
    return p


def main() -> int:
    args = build_parser().parse_args()
    run, dest = Path(args.run), Path(args.dest)
    fp32 = run / "model"
    if not (fp32 / "depth_normal.onnx").is_file():
        print(
            f"{fp32}: no model yet (has the training run finished? colde-train --export-only exports a checkpoint)",
            file=sys.stderr,
        )
        return 2
    train = sorted(str(x) for x in (Path(args.data) / "train").glob("seed-*"))
    test = sorted(str(x) for x in (Path(args.data) / "test").glob("seed-*"))
    int8 = run / "model-int8"
    if int8.exists():
        shutil.rmtree(int8)
    calibration = sorted(
        str(x) for split in args.calibration.split(",") for x in (Path(args.data) / split.strip()).glob("seed-*")
    )
    if not calibration:
        print(f"--calibration {args.calibration}: no seed-* sequences under {args.data}", file=sys.stderr)
        return 2
    frames = 8 * len(calibration)  # eight frames of each clip (96 of the classic colons alone, before)
    subprocess.run(
        [sys.executable, "-m", "exporters.quantize", str(fp32), str(int8), *calibration, "--frames", str(frames)],
        check=True,
        cwd=ROOT,
    )
    a, results, gate = precision_gates(fp32, int8, test, run)
    b = results[list(results)[-1]]  # the runtime the service picks here by default (the last tried)
    chosen, result = (int8, b) if gate["pass"] else (fp32, a)
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(
        chosen, dest, ignore=shutil.ignore_patterns("weights.pt")
    )  # the shipped folder: ONNX and model.json only
    write_model_json(dest, run, args, test, train, a, results, result, gate)
    size = sum(f.stat().st_size for f in dest.iterdir()) / 2**20
    diffs = "; ".join(
        f"{rt}: Abs Rel {g['diff_abs_rel']:+.4f}, normals {g['diff_normal_deg']:+.2f} deg"
        for rt, g in gate["runtimes"].items()
    )
    print(
        f"shipped {chosen.name} -> {dest} ({size:.1f} MiB); Abs Rel {result['overall']['abs_rel']:.4f}; "
        f"gate {'passed' if gate['pass'] else 'failed'} (int8 - fp32, "
        f"{diffs})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
