#!/usr/bin/env bash
# The service image built and run, not only written (docs/deploy.md):
#   bash scripts/container_smoke.sh            # build, run, stream a clip, restart, restore; then two servers and nginx
#   COLDE_SMOKE_PARTS=image bash scripts/container_smoke.sh     # the single container only (parts: manifest image compose)
# 0. docker/kubernetes.yaml validated against the Kubernetes API's schemas (kubernetes-validate --strict);
# 1. an engine: podman (preferred) or docker; none that runs: a clear SKIP and exit 0;
# 2. a base image: $COLDE_BASE if given, else python:3.11-slim if a registry answers, else a local
#    Debian made with debootstrap from the mirror apt uses (localhost/colde-base:bookworm);
# 3. docker/Dockerfile built with that base, the host's pip configuration and package folders
#    lent to the build (a machine that reaches its index only through them);
# 4. the container started with a token and a data folder, /healthz awaited, a phantom clip streamed
#    over the websocket (colde-stream), the mesh and holes downloaded; the container restarted and the
#    session read back from the data folder, the same holes;
# 5. two containers and nginx (docker/nginx.conf) sharing the data folder, as docker/compose.yaml
#    arranges them: a session made through nginx, its owner killed, the next request served by the
#    other server with the session intact.
# Needs the host's .venv (bash scripts/install.sh serve) for the client and the clip.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
TAG=localhost/colde:smoke
WORK=$(mktemp -d /tmp/colde-smoke.XXXXXX)
engine=() run_flags=()
remove_containers() {  # this test's containers, left by an earlier run too (one name at a time: a missing one stops rm)
  [ ${#engine[@]} -eq 0 ] && return 0
  for name in colde-smoke colde-smoke-a colde-smoke-b colde-smoke-nginx; do
    "${engine[@]}" rm -f "$name" >/dev/null 2>&1 || true
  done
}
cleanup() {
  remove_containers
  rm -rf "$WORK"
}
trap cleanup EXIT
TOKEN=smoke-token
parts=${COLDE_SMOKE_PARTS:-manifest image compose}
say() { printf '== %s\n' "$*"; }
skip() { printf 'SKIP container smoke test: %s\n' "$*"; exit 0; }

# -- 0. the Kubernetes manifest, schema-checked (no cluster is run) --------------------------------
if [[ " $parts " == *" manifest "* ]]; then
  if python3 -m venv "$WORK/kv" >/dev/null 2>&1 && "$WORK/kv/bin/pip" install -q kubernetes-validate >/dev/null 2>&1; then
    "$WORK/kv/bin/kubernetes-validate" --strict docker/kubernetes.yaml | sed 's/^/   /'
    say "docker/kubernetes.yaml: schema-valid ($("$WORK/kv/bin/kubernetes-validate" --version))"
  else
    say "docker/kubernetes.yaml: not checked (kubernetes-validate could not be installed)"
  fi
fi

# -- 1. an engine ------------------------------------------------------------------------------
docker_runs() { command -v docker >/dev/null 2>&1 && timeout 20 docker info >/dev/null 2>&1; }
# (a docker client without a daemon, as some machines have, is no engine)
if ! command -v podman >/dev/null 2>&1 && ! docker_runs && [ "$(id -u)" = 0 ] \
  && command -v apt-get >/dev/null 2>&1 && [ "${COLDE_SMOKE_INSTALL:-1}" = 1 ]; then
  say "no container engine: installing podman, runc and debootstrap (apt; COLDE_SMOKE_INSTALL=0 to skip instead)"
  { apt-get install -y -q podman runc debootstrap || { apt-get update -q && apt-get install -y -q podman runc debootstrap; }; } \
    >"$WORK/apt.log" 2>&1 || echo "   (apt could not install them: $(tail -1 "$WORK/apt.log"))"
fi
if command -v podman >/dev/null 2>&1; then
  engine=(podman)
  # crun refuses cgroups in hybrid mode ("cgroups in hybrid mode not supported"); runc runs
  command -v runc >/dev/null 2>&1 && engine+=(--runtime runc)
  run_flags=(--ulimit nofile=1024:1024 --ulimit nproc=1024:1024)
elif docker_runs; then
  engine=(docker)
else
  skip "no container engine (podman or docker) on this machine; apt-get install -y podman runc debootstrap"
fi
[ -x "$PY" ] || { echo "container_smoke: no $PY: run bash scripts/install.sh serve first" >&2; exit 2; }

# -- 2. a base image ---------------------------------------------------------------------------
base=${COLDE_BASE:-}
if [ -z "$base" ]; then
  if timeout 60 "${engine[@]}" pull -q docker.io/library/python:3.11-slim >/dev/null 2>&1; then
    base=docker.io/library/python:3.11-slim
  elif "${engine[@]}" image exists localhost/colde-base:bookworm 2>/dev/null; then
    base=localhost/colde-base:bookworm
  else
    command -v debootstrap >/dev/null 2>&1 || skip "no registry answers and no debootstrap to make a base (apt-get install -y debootstrap)"
    [ "$(id -u)" = 0 ] || skip "no registry answers; making a local base with debootstrap needs root"
    mirror=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources 2>/dev/null \
      | grep -v '^[[:space:]]*#' | grep -o -m1 -E 'https?://[^ ]+/debian/?' || true)
    say "no registry answers: a Debian bookworm base from ${mirror:-http://deb.debian.org/debian} (debootstrap)"
    debootstrap --variant=minbase bookworm "$WORK/rootfs" "${mirror:-http://deb.debian.org/debian}" >"$WORK/debootstrap.log" 2>&1 \
      || { tail -5 "$WORK/debootstrap.log"; skip "debootstrap failed"; }
    tar -C "$WORK/rootfs" -c . | "${engine[@]}" import - localhost/colde-base:bookworm >/dev/null 2>&1
    rm -rf "$WORK/rootfs"
    base=localhost/colde-base:bookworm
  fi
fi
"${engine[@]}" run --rm "${run_flags[@]}" --network host "$base" true >"$WORK/run.log" 2>&1 \
  || skip "${engine[*]} cannot run a container here: $(tail -1 "$WORK/run.log")"
say "base image: $base (${engine[*]} runs it)"

# -- 3. the build, with the host's pip configuration ---------------------------------------------
build=(--network host --build-arg "BASE=$base" -f docker/Dockerfile -t "$TAG")
if [ "${engine[0]}" = podman ]; then
  # pip's settings as one file, and every local folder or file they name, read-only at the same path
  { echo "[global]"; "$PY" -m pip config list 2>/dev/null | sed -n "s/^global\.\([^=]*\)='\(.*\)'$/\1 = \2/p"; } >"$WORK/pip.conf"
  # the CA bundle goes in beside the image's own (its ca-certificates package writes that one)
  cert=$(sed -n 's/^cert = //p' "$WORK/pip.conf")
  if [ -n "$cert" ] && [ -f "$cert" ]; then
    build+=(-v "$cert:/run/colde-pip-ca.crt:ro")
    sed -i 's#^cert = .*#cert = /run/colde-pip-ca.crt#' "$WORK/pip.conf"
  fi
  build+=(-v "$WORK/pip.conf:/etc/pip.conf:ro")
  for path in $(grep -v '^cert = ' "$WORK/pip.conf" | grep -o -E '(file://)?/[^ ]+' | sed 's#^file://##' | sort -u); do
    [ -e "$path" ] || continue
    case "$path" in */simple) path=${path%/simple} ;; esac
    build+=(-v "$path:$path:ro")
  done
fi
say "building $TAG (${engine[*]} build)"
t0=$(date +%s)
"${engine[@]}" build "${build[@]}" . >"$WORK/build.log" 2>&1 || { tail -30 "$WORK/build.log"; echo "container_smoke: the build failed" >&2; exit 1; }
size=$("${engine[@]}" image inspect "$TAG" --format '{{.Size}}')
say "built in $(( $(date +%s) - t0 )) s: $(( size / 1048576 )) MiB"

remove_containers
free_port() { "$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
wait_up() {  # url seconds
  for _ in $(seq "$2"); do
    curl -fsS "$1/healthz" >/dev/null 2>&1 && return 0
    sleep 1
  done
  echo "container_smoke: $1/healthz did not answer in $2 s" >&2
  return 1
}
start() {  # name port data-folder [env ...]
  local name=$1 port=$2 data=$3
  shift 3
  "${engine[@]}" run -d --name "$name" "${run_flags[@]}" --network host -e "COLDE_PORT=$port" -e COLDE_HOST=127.0.0.1 \
    -e "COLDE_API_TOKEN=$TOKEN" -v "$data:/data" "$@" "$TAG" >/dev/null
}

# the clip: a short phantom colon, rendered on the host
"$PY" -m colde_core.phantom.cli "$WORK/clip" --seed 3000 --frames 150 --quiet >/dev/null
mkdir -m 777 "$WORK/data" "$WORK/shared"

# -- 4. one container: stream, download, restart, restore -----------------------------------------
check() { COLDE_API_TOKEN=$TOKEN "$PY" scripts/container_check.py "$@"; }
if [[ " $parts " == *" image "* ]]; then
  port=$(free_port)
  url=http://127.0.0.1:$port
  start colde-smoke "$port" "$WORK/data"
  wait_up "$url" 120 || { "${engine[@]}" logs colde-smoke | tail -20; exit 1; }
  say "container up at $url; streaming a 150-frame phantom clip"
  check stream "$url" "$WORK/clip" "$WORK/out"
  say "restarting the container"
  "${engine[@]}" restart colde-smoke >/dev/null
  wait_up "$url" 120
  check restored "$url" "$WORK/out"
  "${engine[@]}" rm -f colde-smoke >/dev/null
fi

# -- 5. two containers behind nginx (docker/compose.yaml's arrangement), one killed ---------------
if [[ " $parts " == *" compose "* ]]; then
  pa=$(free_port) pb=$(free_port) pn=$(free_port)
  start colde-smoke-a "$pa" "$WORK/shared" -e COLDE_SERVER_NAME=a -e COLDE_SNAPSHOT_INTERVAL_S=1
  start colde-smoke-b "$pb" "$WORK/shared" -e COLDE_SERVER_NAME=b -e COLDE_SNAPSHOT_INTERVAL_S=1
  wait_up "http://127.0.0.1:$pa" 120 && wait_up "http://127.0.0.1:$pb" 120
  # nginx in a container of its own, made from the same base (no registry needed), with docker/nginx.conf
  "${engine[@]}" build --network host --build-arg "BASE=$base" -t localhost/colde-nginx:smoke -f - . >"$WORK/nginx-build.log" 2>&1 <<'DOCKERFILE' || { tail -20 "$WORK/nginx-build.log"; exit 1; }
ARG BASE
FROM ${BASE}
RUN apt-get update && apt-get install -y --no-install-recommends nginx-light && rm -rf /var/lib/apt/lists/*
DOCKERFILE
  mkdir -p "$WORK/nginx"
  sed -e "s/@LISTEN@/127.0.0.1:$pn/" -e "s/@A@/127.0.0.1:$pa/" -e "s/@B@/127.0.0.1:$pb/" -e "s#@PREFIX@#/tmp#" \
    docker/nginx.conf >"$WORK/nginx/nginx.conf"
  "${engine[@]}" run -d --name colde-smoke-nginx "${run_flags[@]}" --network host -v "$WORK/nginx:/conf:ro" \
    localhost/colde-nginx:smoke nginx -c /conf/nginx.conf -g 'daemon off;' >/dev/null
  url=http://127.0.0.1:$pn
  wait_up "$url" 60
  say "two servers (a, b) behind nginx at $url, sharing one data folder"
  check first "$url" "$WORK/clip" "$WORK/two" 40
  sid=$(cat "$WORK/two/session_id")
  sleep 3  # the owner snapshots every second here (COLDE_SNAPSHOT_INTERVAL_S=1)
  say "killing colde-smoke-${sid:0:1}, the owner of session $sid"
  "${engine[@]}" kill colde-smoke-"${sid:0:1}" >/dev/null
  check failover "$url" "$WORK/clip" "$WORK/two"
fi
say "container smoke test passed"
