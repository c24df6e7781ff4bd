"""Where a running colde-serve spends its time, read by a sampling profiler (py-spy) that does
not change it, while one clip streams at 20 fps with the viewer's polling beside it.

    .venv/bin/pip install py-spy
    .venv/bin/python benchmarks/investigations/profile_server.py --clip data/phantom/test/seed-3000 \\
        [--model DIR] [--load N] [--out out/profile] [--native]

Writes ``OUT/flame.svg`` (py-spy's flame graph, per thread) and ``OUT/raw.txt`` (its collapsed
stacks) and prints the share of samples per thread and the leading frames of each thread, the
stream's answers beside them. ``--load N``: N busy processes beside the server, as
``benchmarks/live_map.py --load``.
"""

from __future__ import annotations

import argparse
import collections
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/

from live_map import busy_processes, stream_live  # noqa: E402
from stream_load import free_port  # noqa: E402

from colde_core.readers import open_sequence  # noqa: E402
from server.client import ColdeClient  # noqa: E402

BIN = Path(sys.executable).parent


def summarise(raw: Path, top: int = 8) -> None:
    """Samples per thread, and per thread the functions most often at the top of the stack."""
    threads: collections.Counter = collections.Counter()
    leaves: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    inclusive: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        if frames[0].startswith("process"):  # --subprocesses: the process, then the thread
            frames = [f"{frames[1]} in {frames[0].split(':')[0]}"] + frames[2:]
        thread, n = frames[0], int(count)
        threads[thread] += n
        leaves[thread][frames[-1].split(" (")[0]] += n
        for f in set(fr.split(" (")[0] for fr in frames[1:]):
            inclusive[thread][f] += n
    total = sum(threads.values())
    print(f"{total} samples")
    for thread, n in threads.most_common():
        print(f"\n{100 * n / total:5.1f}%  {thread}")
        for name, k in inclusive[thread].most_common(top):
            print(f"        {100 * k / total:5.1f}% (incl.)  {name}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clip", required=True)
    p.add_argument("--model", default=None)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--load", type=int, default=0)
    p.add_argument("--native", action="store_true", help="py-spy --native: the extension code's frames too")
    p.add_argument("--out", default="out/profile")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    cmd = [str(BIN / "colde-serve"), "--port", str(port), "--data-dir", str(out / "data")]
    cmd += ["--model", args.model] if args.model else []
    server = subprocess.Popen(cmd, stdout=open(out / "server.log", "w"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    client = ColdeClient(url)
    client.wait_until_up(90)
    seq = open_sequence(args.clip)
    seconds = len(seq) / args.fps + 5
    spy = [str(BIN / "py-spy"), "record", "--pid", str(server.pid), "--rate", "50", "--threads", "--subprocesses"]
    spy += ["--nonblocking"]  # read without pausing it
    spy += ["--native"] if args.native else []
    busy = busy_processes(args.load, seconds + 10) if args.load else []
    flame = subprocess.Popen(spy + ["--format", "flamegraph", "-o", str(out / "flame.svg"), "-d", str(int(seconds))])
    time.sleep(1.0)
    try:
        s = stream_live(client, url, seq, args.fps, True, out / "result")
    finally:
        flame.wait(seconds + 60)
    raw = subprocess.Popen(spy + ["--format", "raw", "-o", str(out / "raw.txt"), "-d", str(int(seconds))])
    s2 = stream_live(client, url, seq, args.fps, True, out / "result2")  # the same again, for the collapsed stacks
    raw.wait(seconds + 60)
    for b in busy:
        b.kill()
    server.terminate()
    server.wait(30)
    for name, r in (("flame graph run", s), ("raw run", s2)):
        print(
            f"{name}: {r['frames']} frames, {r['dropped']} dropped, {r['lost']} lost, {r['fps']:.1f} fps, "
            f"p95 {r['latency_ms']['p95']:.0f} ms"
        )
    summarise(out / "raw.txt")


if __name__ == "__main__":
    main()
