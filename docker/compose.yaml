# `docker compose -f docker/compose.yaml up dashboard`: the dashboard on http://127.0.0.1:8000
# over ./data and ./runs. `docker compose -f docker/compose.yaml run --rm train train ...` trains
# on a GPU. Ports are published on the loopback interface only: nothing outside this machine can
# reach them. Not run in the project's own environment (no Docker engine there); see docs/docker.md.
name: ledpretext

services:
  dashboard:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ledpretext:cpu
    # The mounted folders must be writable by this user (index caches, map cache, demo files).
    user: "${LEDPRETEXT_UID:-1000}:${LEDPRETEXT_GID:-1000}"
    environment:
      LEDPRETEXT_TOKEN: ${LEDPRETEXT_TOKEN:-}
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8081:8081"
    volumes:
      - ${LEDPRETEXT_DATA:-../data}:/data
      - ${LEDPRETEXT_RUNS:-../runs}:/runs

  train:
    profiles: ["train"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: ledpretext:cuda
    user: "${LEDPRETEXT_UID:-1000}:${LEDPRETEXT_GID:-1000}"
    volumes:
      - ${LEDPRETEXT_DATA:-../data}:/data
      - ${LEDPRETEXT_RUNS:-../runs}:/runs
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
