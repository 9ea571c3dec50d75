# HumanLike on PostgreSQL: `docker compose up --build` (add `--scale worker=4` for more workers;
# HUMANLIKE_WEB_PROCESSES=4 for four web processes behind the api's nginx).
# Configure with the same HUMANLIKE_* variables as everywhere else (an .env file works).
# Every worker and the api keep the artifacts (policies, checkpoints, clips, exports) in
# PostgreSQL, so a job a dead worker left is resumed by any other from its checkpoint; the
# app-data volume holds the generated secret key and their read cache. Files an older version
# left in /data/artifacts: `docker compose exec api humanlike artifacts migrate`, once.
# GPU workers (the NVIDIA Container Toolkit on the host): `docker compose --profile gpu up
# --scale worker=0 --scale worker-gpu=2` (or both kinds side by side).
name: humanlike

x-humanlike-environment: &humanlike-environment
  HUMANLIKE_DATABASE_URL: postgresql+psycopg://humanlike:${POSTGRES_PASSWORD:-humanlike}@db:5432/humanlike
  HUMANLIKE_DATA_DIR: /data
  HUMANLIKE_ARTIFACTS_DIR: /data/artifacts
  HUMANLIKE_SECRET_KEY: ${HUMANLIKE_SECRET_KEY:-}
  HUMANLIKE_DEVICE: ${HUMANLIKE_DEVICE:-auto}

x-humanlike-build: &humanlike-build
  context: .
  dockerfile: Dockerfile

services:
  db:
    image: postgres:16
    # Each web process may open 50 connections (app.db: POOL_SIZE + POOL_OVERFLOW), each worker
    # a few: room for HUMANLIKE_WEB_PROCESSES up to 4 and a dozen workers.
    command: ["postgres", "-c", "max_connections=300"]
    environment:
      POSTGRES_USER: humanlike
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-humanlike}
      POSTGRES_DB: humanlike
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U humanlike -d humanlike"]
      interval: 5s
      timeout: 5s
      retries: 12

  api:
    # HUMANLIKE_WEB_PROCESSES web processes behind nginx in this container, on port 8000
    # (docs/scaling.md); more hosts: one api per host behind the site's own balancer.
    build: *humanlike-build
    image: humanlike:local
    command: ["humanlike", "serve"]
    environment:
      <<: *humanlike-environment
      HUMANLIKE_HOST: 0.0.0.0
      HUMANLIKE_PORT: "8000"
      HUMANLIKE_WEB_PROCESSES: ${HUMANLIKE_WEB_PROCESSES:-2}
      HUMANLIKE_ADMIN_EMAIL: ${HUMANLIKE_ADMIN_EMAIL:-admin@localhost}
      HUMANLIKE_ADMIN_PASSWORD: ${HUMANLIKE_ADMIN_PASSWORD:-}
    ports:
      - "${HUMANLIKE_PORT:-8000}:8000"
    volumes:
      - app-data:/data
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 6

  worker:
    # Scalable: no container name, no published port.
    build: *humanlike-build
    image: humanlike:local
    command: ["humanlike", "worker"]
    environment: *humanlike-environment
    volumes:
      - app-data:/data
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_healthy  # the api applies the migrations at start

  worker-gpu:
    # The worker on the host's NVIDIA GPUs: only with `--profile gpu`; scales like `worker`.
    profiles: ["gpu"]
    build: *humanlike-build
    image: humanlike:local
    command: ["humanlike", "worker"]
    environment:
      <<: *humanlike-environment
      HUMANLIKE_DEVICE: cuda
    volumes:
      - app-data:/data
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1  # GPUs per worker container
              capabilities: [gpu]

volumes:
  db-data:
  app-data:
