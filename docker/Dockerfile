# ColDE reconstruction service, CPU (OpenVINO / ONNX Runtime; no torch).
#   docker build -f docker/Dockerfile -t colde .
#   docker run -p 8000:8000 -e COLDE_API_TOKEN=change-me -v colde-data:/data colde
# BASE is any Debian-family image: the public python:3.11-slim by default, or a local one where no
# registry is reachable (scripts/container_smoke.sh makes one with debootstrap and builds with it:
# docs/deploy.md). Equivalent to the README's install (scripts/install.sh serve) + colde-serve.
ARG BASE=python:3.11-slim
FROM ${BASE}

# Open3D's module links against libusb, OpenMP, EGL, GL and X11 (its renderer; never used here).
# python3 and its venv module come with a bare Debian base; python:3.11-slim has them already.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libegl1 libgl1 libx11-6 ca-certificates \
    $(command -v python3 >/dev/null 2>&1 || echo python3 python3-venv) \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 colde \
 && python3 -m venv /opt/colde
ENV PATH=/opt/colde/bin:$PATH

WORKDIR /app
COPY pyproject.toml README.md ./
COPY colde_core colde_core
COPY fusion fusion
COPY exporters exporters
COPY server server
COPY models models
# Open3D's CPU build (open3d-cpu: the same module without CUDA and the ML ops) in place of the
# open3d the package names; then the package's other dependencies as pyproject.toml lists them.
RUN pip install --no-cache-dir open3d-cpu \
 && python3 -c "import subprocess, sys, tomllib; deps = [d for d in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if not d.startswith('open3d')]; subprocess.check_call([sys.executable, '-m', 'pip', 'install', '--no-cache-dir', *deps])" \
 && pip install --no-cache-dir --no-deps . \
 && python3 -c "import open3d, onnxruntime, fastapi, server.app" \
 && mkdir -p /data && chown colde /data

USER colde
# Every setting is a COLDE_* variable (server/settings.py): COLDE_API_TOKEN, COLDE_MAX_SESSIONS,
# COLDE_IDLE_TIMEOUT_S, COLDE_THREADS, COLDE_PROVIDERS, COLDE_MODEL ...
ENV COLDE_HOST=0.0.0.0 \
    COLDE_PORT=8000 \
    COLDE_DATA_DIR=/data \
    COLDE_MODEL=/app/models/colde-phantom
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
  CMD python -c "import httpx,os,sys; sys.exit(httpx.get(f'http://127.0.0.1:{os.environ[\"COLDE_PORT\"]}/healthz', timeout=4).status_code != 200)"
CMD ["colde-serve"]
