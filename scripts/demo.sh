#!/usr/bin/env bash
# The main job on a fresh machine, in one command: install, start the reconstruction service
# with the shipped model, stream a phantom colonoscopy clip to it over the real websocket,
# save and score the result, and leave the service running.
#   bash scripts/demo.sh            (COLDE_PORT=8000, COLDE_MODEL=models/colde-phantom by default)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh serve
out=out/demo
port="${COLDE_PORT:-8000}"
url="http://127.0.0.1:$port"
mkdir -p "$out"

# A test colon (seed 3000: never seen in training), 10 s at 20 fps, with ground truth.
if [ ! -f "$out/clip/phantom.json" ]; then
  rm -rf "$out/clip"
  .venv/bin/colde-sim "$out/clip" --seed 3000 --frames 200 --quiet
fi

if .venv/bin/python -c "import httpx,sys; sys.exit(httpx.get('$url/healthz', timeout=1).status_code != 200)" 2>/dev/null; then
  echo "== a service already answers at $url: streaming to it"
else
  echo "== starting colde-serve at $url (log: $out/server.log)"
  # The service restores the sessions it finds in its data folder (nothing is lost on a restart);
  # each demo run leaves one, so a fresh demo server starts from an empty folder (the results of
  # earlier runs stay in $out/result): restored sessions took the cores and memory of the stream,
  # and the fifth run met the session limit.
  rm -rf "$out/sessions"
  nohup .venv/bin/colde-serve --port "$port" --data-dir "$out/sessions" > "$out/server.log" 2>&1 &
  echo $! > "$out/server.pid"
  for _ in $(seq 120); do
    .venv/bin/python -c "import httpx,sys; sys.exit(httpx.get('$url/healthz', timeout=1).status_code != 200)" 2>/dev/null && break
    kill -0 "$(cat "$out/server.pid")" 2>/dev/null || { echo "colde-serve exited:"; tail -20 "$out/server.log"; exit 1; }
    sleep 0.5
  done
fi

echo "== streaming $out/clip at its real frame rate"
.venv/bin/colde-stream "$out/clip" --server "$url" --out "$out/result"
echo "== scoring against the phantom's ground truth"
.venv/bin/colde-eval recon "$out/result" "$out/clip" --json "$out/result/eval.json" || true
echo
echo "Service:  $url   (API docs: $url/docs, metrics: $url/metrics; with --token they need it too); it keeps running."
echo "Result:   $out/result/picture.png  (mesh with the unsurveyed wall marked), report.html (the withdrawal report), mesh.ply, holes.json, trajectory.txt"
echo "Offline, every frame refined (the live service refines behind its answers and passes frames over when the cores are busy):"
echo "          .venv/bin/colde-reconstruct $out/clip --out $out/offline && .venv/bin/colde-eval recon $out/offline $out/clip"
[ -f "$out/server.pid" ] && echo "Stop it:  kill $(cat "$out/server.pid")"
