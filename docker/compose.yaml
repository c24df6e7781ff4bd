# Two colde-serve containers behind nginx, sharing one data volume (docs/service.md, "More than
# one server"). scripts/container_smoke.sh runs the same arrangement (these images, docker/nginx.conf,
# one data folder, a server killed) by hand on the host's network; this file's own bridge network
# and service names are not run here (docs/deploy.md).
#   COLDE_API_TOKEN=change-me docker compose -f docker/compose.yaml up --build
#   COLDE_BASE=localhost/colde-base:bookworm ...    # a local base image where no registry answers
services:
  colde-a:
    build: { context: .., dockerfile: docker/Dockerfile, args: { BASE: "${COLDE_BASE:-python:3.11-slim}" } }
    environment: { COLDE_SERVER_NAME: a, COLDE_API_TOKEN: "${COLDE_API_TOKEN:?set a token}", COLDE_DATA_DIR: /data }
    volumes: [colde-data:/data]
  colde-b:
    build: { context: .., dockerfile: docker/Dockerfile, args: { BASE: "${COLDE_BASE:-python:3.11-slim}" } }
    environment: { COLDE_SERVER_NAME: b, COLDE_API_TOKEN: "${COLDE_API_TOKEN:?set a token}", COLDE_DATA_DIR: /data }
    volumes: [colde-data:/data]
  nginx:
    image: nginx:1.27
    ports: ["8000:8000"]
    depends_on: [colde-a, colde-b]
    # docker/nginx.conf with @LISTEN@ = 8000, @A@ = colde-a:8000, @B@ = colde-b:8000, @PREFIX@ = /tmp
    command: >
      sh -c "sed -e 's/@LISTEN@/8000/' -e 's/@A@/colde-a:8000/' -e 's/@B@/colde-b:8000/' -e 's#@PREFIX@#/tmp#' /conf/nginx.conf > /etc/nginx/nginx.conf && nginx -g 'daemon off;'"
    volumes: [./nginx.conf:/conf/nginx.conf:ro]
volumes:
  colde-data: {}
