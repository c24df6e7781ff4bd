"""The real-time benchmark: a phantom clip through the real per-frame pipeline, as the server
runs it (JPEG decode, two workers: prepare = undistort + depth/normal net + PoseNet, fuse =
tracking + integration; answer JSON encoded; mesh and holes in the mesher process).

    .venv/bin/python benchmarks/bench.py [--model models/colde-phantom] [--clip data/phantom/test/seed-3000]
        [--fp32-model DIR] [--provider CPUExecutionProvider] [--threads N] [--json FILE]

Prints, for both "as fast as possible" and "paced at 20 fps" (queue of 2, the oldest waiting
frame dropped as in the server): per-stage milliseconds (median, p95), frames per second,
p50 / p95 / p99 latency (arrival to answer), drops, peak memory; then the depth+normal network
alone in ONNX Runtime against PyTorch eager (same architecture and input, torch's threads = the
machine's cores), and the accuracy gate of the model's precision when the fp32 model is given.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from report import ranges  # benchmarks/report.py, beside this script

from colde_core import overrides, tum
from colde_core.inference import ModelFolder
from colde_core.meshio import write_mesh
from colde_core.readers import open_sequence
from colde_core.types import Frame
from fusion.config import ReconConfig, config_from_dict, live_config
from fusion.pipeline import FramePipeline, Item
from fusion.reconstruction import Reconstruction
from server.session import frame_message


def cpu_name() -> str:
    """The CPU's model name with its family and model numbers (one name, "AMD EPYC", covers CPUs
    whose networks run 4x apart) and the vector extensions the int8 kernels use."""
    info = {}
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        return platform.processor() or platform.machine()
    flags = set(info.get("flags", "").split())
    simd = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8") if f in flags]
    family, number = info.get("cpu family", "?"), info.get("model", "?")
    return f"{info.get('model name', '?')} (family {family}, model {number}; {' '.join(simd) or 'no AVX2'})"


def save_map(out: Path, update, recon: Reconstruction) -> None:
    """The map as colde-reconstruct writes it (mesh.ply, holes.json, trajectory.txt, summary.json
    with the config), for colde-eval recon."""
    out.mkdir(parents=True, exist_ok=True)
    write_mesh(out / "mesh.ply", update.vertices, update.triangles, update.colors)
    (out / "holes.json").write_text(json.dumps(update.report.to_json(), indent=2))
    tum.write(out / "trajectory.txt", *recon.trajectory())
    (out / "summary.json").write_text(
        json.dumps({"config": dataclasses.asdict(recon.cfg), "counts": recon.counts}, indent=2)
    )


def stage_table(stages: list[dict], updates: list[dict]) -> dict:
    """Per-stage milliseconds (median, p95) of the processed frames, and the mesher's per update."""
    names = ["decode", "undistort", "resize", "net", "pose", "track", "integrate", "handover", "encode"]
    table = {}
    for name in names:
        v = np.array([st.get(name, 0.0) for st in stages])
        table[name] = {"p50": float(np.median(v)), "p95": float(np.percentile(v, 95))}
    mesh = np.array([u.get("mesh", 0.0) + u.get("holes", 0.0) for u in updates]) if updates else np.zeros(1)
    table["mesh+holes (mesher process, per update)"] = {
        "p50": float(np.median(mesh)),
        "p95": float(np.percentile(mesh, 95)),
    }
    return table


def run(model, seq, jpegs, paced_fps: float | None, cfg: ReconConfig, out: Path | None = None) -> dict:
    """Stream ``jpegs`` through decode -> prepare -> fuse -> encode on the service's pipeline
    (fusion/pipeline.py: two workers, a queue of 2, the oldest waiting frame dropped)."""
    n = len(jpegs)
    arrivals = np.zeros(n)
    answers = np.full(n, np.nan)
    status = [""] * n
    why = [""] * n
    stages: list[dict] = [None] * n
    updates = []
    recon = Reconstruction(
        seq.intrinsics, copy.deepcopy(cfg), model=model, on_update=lambda u: updates.append(u.timings_ms)
    )

    def prepare(item: Item, light: bool = False):
        t0 = time.perf_counter()
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(item.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        decode = 1000 * (time.perf_counter() - t0)
        p = recon.prepare(Frame(item.index, rgb), light)
        p.timings_ms["decode"] = decode
        return p

    def fuse(item: Item, p) -> None:
        r = recon.fuse(p)
        t0 = time.perf_counter()
        latency = 1000 * (t0 - item.received)
        json.dumps(
            frame_message(
                item.index, r.status, r.T_world_cam, latency, recon.latest.report.coverage, r.error, r.timings_ms
            )
        )
        r.timings_ms["encode"] = 1000 * (time.perf_counter() - t0)
        answers[item.index], arrivals[item.index] = time.perf_counter(), item.received
        status[item.index], why[item.index], stages[item.index] = r.status, r.error, r.timings_ms

    def drop(item: Item) -> None:
        status[item.index], answers[item.index], arrivals[item.index] = "dropped", time.perf_counter(), item.received

    # paced, as the service: a frame is prepared light (PoseNet alone) while the refiner is behind
    live = {"hold": recon.behind, "mapping": recon.mapping, "prepare_light": lambda item: prepare(item, light=True)}
    pipeline = FramePipeline(prepare, fuse, drop, queue_frames=2, name="bench", **(live if paced_fps else {}))
    t_start = time.perf_counter()
    for i in range(n):
        if paced_fps:
            delay = t_start + i / paced_fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        pipeline.submit(i, jpegs[i], block=paced_fps is None)  # as fast as possible: never drop, keep two waiting
    pipeline.drain()
    pipeline.close()
    wall = time.perf_counter() - t_start
    update = recon.finish()
    if out is not None:
        save_map(out, update, recon)
    f = recon.refiner
    refiner = {"refined": f.refined, "passed_over": f.passed_over, "errors": f.errors} if f else None
    map_counts = dict(recon.counts)
    recon.close()
    reasons: dict[str, int] = {}
    for i in range(n):
        if status[i] == "lost":
            reasons[why[i].split(" (")[0]] = reasons.get(why[i].split(" (")[0], 0) + 1
    processed = [i for i in range(n) if status[i] in ("tracked", "lost")]
    lat = 1000 * (answers[processed] - arrivals[processed])
    table = stage_table([stages[i] for i in processed], updates)
    return {
        "fps": len(processed) / wall,
        "frames": n,
        "processed": len(processed),
        "dropped": status.count("dropped"),
        "lost": status.count("lost"),
        "latency_ms": {k: float(np.percentile(lat, q)) for k, q in (("p50", 50), ("p95", 95), ("p99", 99))},
        "stages_ms": table,
        "mesher_updates": len(updates),
        "refiner": refiner,
        "map_counts": map_counts,
        "lost_reasons": reasons,
        "dropped_at": ranges([i for i in range(n) if status[i] == "dropped"]),
    }


def time_net(model: ModelFolder, rgb: np.ndarray, runs: int = 40) -> float:
    x = model.input_tensor(rgb)
    outputs = ["depth", "normal"] if model.normals else ["depth"]  # normals=False: the depth alone
    for _ in range(5):
        model.depth_session(outputs, {"image": x})
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        model.depth_session(outputs, {"image": x})
        t.append(time.perf_counter() - t0)
    return 1000 * float(np.median(t))


def time_torch(height: int, width: int, rgb: np.ndarray, runs: int = 40) -> float | None:
    try:
        import torch

        from colde_core.train.networks import DepthNormalNet
    except ImportError:
        return None
    torch.set_num_threads(os.cpu_count() or 1)
    net = DepthNormalNet().eval()
    x = (
        torch.from_numpy(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None].float()
        / 255
    )
    with torch.inference_mode():
        for _ in range(5):
            net(x, with_normals=True)
        t = []
        for _ in range(runs):
            t0 = time.perf_counter()
            net(x, with_normals=True)
            t.append(time.perf_counter() - t0)
    return 1000 * float(np.median(t))


def multiply_adds(height: int, width: int) -> dict[str, float] | None:
    """The depth+normal network's multiply-adds a frame, by part, counted over the convolutions
    the exported model runs (the decoders' coarser output heads are left out, as the export
    leaves them)."""
    try:
        import torch

        from colde_core.train.export import DepthNormalExport
        from colde_core.train.networks import DepthNormalNet
    except ImportError:
        return None
    net = DepthNormalNet().eval()
    counts: dict[str, float] = {}

    def count(name):
        def hook(module, inputs, output):
            if ".outconv." in f".{name}" and not name.split("outconv.")[1].startswith("0."):
                return
            part = name.split(".")[0]
            per_output = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
            counts[part] = counts.get(part, 0.0) + output.numel() * per_output

        return hook

    for name, module in net.named_modules():
        if isinstance(module, torch.nn.Conv2d):
            module.register_forward_hook(count(name))
    with torch.inference_mode():
        DepthNormalExport(net)(torch.zeros(1, 3, height, width))
    return counts


def print_run(label: str, r: dict) -> None:
    """One pipeline run's figures: fps, latency, drops, the refiner, per-stage times."""
    lat = r["latency_ms"]
    print(
        f"\n== {label}: {r['fps']:.1f} fps end to end; latency p50 {lat['p50']:.1f} "
        f"/ p95 {lat['p95']:.1f} / p99 {lat['p99']:.1f} ms; dropped {r['dropped']}/{r['frames']}, "
        f"lost {r['lost']}"
    )
    if r["dropped"]:
        print(f"   dropped frames: {r['dropped_at']}")
    if r["lost_reasons"]:
        print(f"   lost: {r['lost_reasons']}")
    if r["refiner"]:
        f = r["refiner"]
        print(
            f"   refined behind the answers: {f['refined']} frames, {f['passed_over']} "
            f"passed over, {f['errors']} errors; in the map {r['map_counts']['tracked']} "
            f"tracked, {r['map_counts']['lost']} lost"
        )
    print("   stage                                   p50 ms    p95 ms")
    for name, v in r["stages_ms"].items():
        print(f"   {name:<38}{v['p50']:8.2f}  {v['p95']:8.2f}")


def time_networks(args, model, rgb, out: dict) -> dict:
    """The depth+normal network alone on each runtime installed here (the pipeline's, ONNX
    Runtime's CPU provider, and the fp32 model when given) against PyTorch eager; into ``out``.
    The variants timed, by label."""
    torch_ms = time_torch(model.height, model.width, rgb)
    # The same network on each runtime installed here: the one the pipeline ran, ONNX Runtime's
    # CPU provider, and the fp32 model (when given) on each.
    full = ModelFolder(args.model, providers=args.provider, threads=args.threads, thread_limit=args.fusion_threads)
    variants = {f"{model.providers[0]}, {model.runtime_precision}": full}
    variants[f"{model.providers[0]}, {model.runtime_precision}, the depth alone (as the map runs it)"] = model
    if model.providers[0] != "CPUExecutionProvider":
        cpu = ModelFolder(args.model, providers=["CPUExecutionProvider"], threads=args.threads)
        variants[f"CPUExecutionProvider, {cpu.runtime_precision}"] = cpu
    if args.fp32_model:
        for prov in dict.fromkeys([model.providers[0], "CPUExecutionProvider"]):
            m = ModelFolder(args.fp32_model, providers=[prov], threads=args.threads)
            variants[f"{prov}, {m.runtime_precision}"] = m
    print(f"\n== depth+normal network alone, input {model.height} x {model.width}, batch 1, {os.cpu_count()} cores")
    print(f"   {'runtime, precision':<58}{'ms':>8}   vs PyTorch eager")
    out["net_ms"] = {}
    for label, m in variants.items():
        ms = time_net(m, rgb)
        out["net_ms"][label] = ms
        ratio = f"{torch_ms / ms:.1f}x faster" if torch_ms else "-"
        print(f"   {label:<58}{ms:8.2f}   {ratio}")
    if torch_ms is not None:
        out["net_ms"]["torch_eager_fp32"] = torch_ms
        print(f"   {'PyTorch eager, fp32 (' + str(os.cpu_count()) + ' threads)':<58}{torch_ms:8.2f}")
        used = out["net_ms"][next(iter(variants))]
        print(f"   the pipeline's runtime is {torch_ms / used:.1f}x faster than PyTorch eager (bar: 3x)")
        macs = multiply_adds(model.height, model.width)
        total = sum(macs.values())
        out["net_multiply_adds"] = macs
        print(
            f"   the network is {total / 1e9:.2f} G multiply-adds a frame "
            f"({', '.join(f'{k} {v / 1e9:.2f}' for k, v in macs.items())}): "
            f"{total / used / 1e6:.0f} G a second at {used:.2f} ms; 8 ms would need {total / 8 / 1e6:.0f}"
        )
    else:
        print("   PyTorch eager: torch is not installed (the [train] extra)")
    return variants


def gate_table(args, variants: dict) -> dict:
    """Each lower-precision variant's depth accuracy against the fp32 model's on ONNX Runtime CPU,
    on the clip's sibling test colons (every 4th frame), with the gate's verdict."""
    from colde_core.evaluate import GATE_ABS_REL, GATE_NORMAL_DEG, evaluate_depth, precision_gate

    test = [str(p) for p in sorted(Path(args.clip).parent.glob("seed-*"))]
    ref = evaluate_depth(
        ModelFolder(args.fp32_model, providers=["CPUExecutionProvider"]), test, every=4, progress=False
    )["overall"]
    print(
        f"\n== accuracy gate on {len(test)} test colons (every 4th frame), against fp32 on ONNX Runtime CPU: "
        f"Abs Rel {ref['abs_rel']:.4f}, normals median {ref.get('normal_median_deg', float('nan')):.2f} deg"
    )
    gate = {"fp32 reference": ref}
    for label, m in variants.items():
        if m.runtime_precision == "fp32":
            continue
        r = evaluate_depth(m, test, every=4, progress=False)["overall"]
        g = precision_gate(ref, r)
        gate[label] = {**r, "pass": g["pass"]}
        print(
            f"   {label:<58} Abs Rel {r['abs_rel']:.4f} ({g['diff_abs_rel']:+.4f}, "
            f"allowed {GATE_ABS_REL}); normals {r.get('normal_median_deg', float('nan')):.2f} "
            "deg "
            f"({g['diff_normal_deg']:+.2f}, allowed {GATE_NORMAL_DEG:g}): {'PASS' if g['pass'] else 'FAIL'}"
        )
    return gate


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--clip", default="data/phantom/test/seed-3000")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument(
        "--fp32-model",
        help="the fp32 model the shipped one was quantized from: time it too and print the accuracy gate",
    )
    p.add_argument("--provider", action="append")
    p.add_argument("--threads", type=int)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="fusion/config.py setting, e.g. deferred=false (default: the live service's config)",
    )
    p.add_argument(
        "--out", help="write the paced run's map here (mesh.ply, holes.json, trajectory.txt) for colde-eval recon"
    )
    p.add_argument(
        "--fusion-threads",
        type=int,
        default=1,
        help="Open3D's threads, as colde-serve --fusion-threads (default 1, the server's; 0: Open3D's choice)",
    )
    p.add_argument("--json")
    return p


def main() -> None:
    args = build_parser().parse_args()
    import open3d as o3d

    o3d.utility.set_max_threads(args.fusion_threads)  # as the server sets it
    seq = open_sequence(args.clip)
    jpegs = [
        cv2.imencode(".jpg", cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        for i in range(min(args.frames, len(seq)))
    ]
    model = ModelFolder(
        args.model, providers=args.provider, threads=args.threads, thread_limit=args.fusion_threads, normals=False
    )
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} cores; model {args.model} "
        f"({model.runtime_precision}, input {model.height} x {model.width}); "
        f"providers {model.providers}"
    )
    print(f"clip {args.clip}: {len(jpegs)} frames of {seq.intrinsics.width} x {seq.intrinsics.height}, JPEG q90")
    cfg = live_config(config_from_dict(overrides.nested(overrides.parse(args.set))))  # as the service runs it
    print(f"tracker: {cfg.tracker.method}" + (f" ({', '.join(args.set)})" if args.set else ""))
    out = {
        "machine": cpu_name(),
        "cores": os.cpu_count(),
        "model": args.model,
        "precision": model.runtime_precision,
        "providers": model.providers,
        "tracker": cfg.tracker.method,
        "set": args.set,
    }
    for label, fps in (("as fast as possible", None), ("paced at 20 fps", 20.0)):
        out[label] = run(model, seq, jpegs, fps, cfg, Path(args.out) if args.out and fps else None)
        print_run(label, out[label])
    rgb = seq[0].rgb
    variants = time_networks(args, model, rgb, out)
    if args.fp32_model:
        out["gate"] = gate_table(args, variants)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory of the frame process: {peak:.0f} MiB")
    out["peak_mib"] = peak
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
