#!/usr/bin/env bash
# Re-vendor three.js for the viewer from the npm registry (no CDN at run time).
set -euo pipefail
cd "$(dirname "$0")/.."
version="${1:-0.170.0}"
tmp=$(mktemp -d)
(cd "$tmp" && npm pack "three@$version" >/dev/null && tar xzf "three-$version.tgz")
dest=server/static/vendor
cp "$tmp/package/build/three.module.min.js" "$tmp/package/examples/jsm/controls/OrbitControls.js" \
   "$tmp/package/examples/jsm/loaders/PLYLoader.js" "$tmp/package/LICENSE" "$dest/"
echo "three@$version" > "$dest/VERSION"
rm -rf "$tmp"
echo "vendored three@$version into $dest"
