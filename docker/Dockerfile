# ColDE reconstruction service, CPU (ONNX Runtime CPU provider).
#   docker build -f docker/Dockerfile -t colde .
#   docker run -p 8000:8000 -e COLDE_API_TOKEN=change-me -v colde-data:/data colde
# Equivalent to the README's install (scripts/install.sh serve) + colde-serve. Untested here:
# no Docker engine runs on the development machine.
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 colde

WORKDIR /app
COPY pyproject.toml README.md ./
COPY colde_core colde_core
COPY fusion fusion
COPY exporters exporters
COPY server server
COPY models models
RUN pip install --no-cache-dir . && mkdir -p /data && chown colde /data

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
