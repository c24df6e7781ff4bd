#!/usr/bin/env bash
# The main job on a fresh machine: install, render a phantom colonoscopy clip with ground
# truth, and write a picture of it (frames | depth | normals).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh serve
out="${1:-out/demo}"
rm -rf "$out"
.venv/bin/colde-sim "$out" --seed 0 --frames 120 --preview
echo
echo "Sequence folder: $out   (camera.json, rgb/, depth/, normals/, poses.txt, mesh.ply, surveyed.npy)"
echo "Look at:         $out/preview.png"
