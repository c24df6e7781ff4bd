# Two colde-serve containers behind nginx, sharing one data volume (docs/service.md, "More than
# one server"). Untested here: no Docker engine runs on the development machine; the same
# arrangement on loopback is tests/server/test_two_servers.py.
#   docker compose -f docker/compose.yaml up --build
services:
  colde-a:
    build: { context: .., dockerfile: docker/Dockerfile }
    environment: { COLDE_SERVER_NAME: a, COLDE_API_TOKEN: "${COLDE_API_TOKEN:?set a token}", COLDE_DATA_DIR: /data }
    volumes: [colde-data:/data]
  colde-b:
    build: { context: .., dockerfile: docker/Dockerfile }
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
