# The service on one or more machines: Redis (AOF), the API, CPU workers, and a GPU worker profile.
#   docker compose -f docker/compose.yaml up --build            # API on :8000, 2 CPU workers
#   docker compose -f docker/compose.yaml --profile gpu up      # plus a GPU worker (NVIDIA toolkit)
#     for the official preset: RDMESH_OFFICIAL_HOST_DIR (released R-DMesh checkpoints, official layout
#     or an `rdmesh import-official` file's folder) and RDMESH_WAN_HOST_DIR (Wan2.2-TI2V-5B-Diffusers)
# Storage is one named volume shared by the API and the workers; on several machines mount the same
# shared filesystem (NFS, ...) at /data instead, and point RDMESH_REDIS_URL at one Redis.
name: rdmesh

x-app: &app
  image: rdmesh:${RDMESH_TAG:-dev}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
  environment: &env
    RDMESH_REDIS_URL: redis://redis:6379/0
    RDMESH_STORAGE_ROOT: /data/storage
    RDMESH_JOB_TIMEOUT_S: "900"
    RDMESH_RETENTION_S: "86400"
  volumes:
    - storage:/data
  read_only: true
  tmpfs:
    - /tmp
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  user: "10001:10001"
  restart: unless-stopped
  networks: [backend]
  depends_on:
    redis:
      condition: service_healthy

x-worker-health: &worker-health
  test: ["CMD", "python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime(os.environ['RDMESH_HEALTH_FILE']) > 60)"]
  interval: 15s
  timeout: 5s
  retries: 3
  start_period: 300s

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    networks: [backend]  # internal only: no published port (RQ's payloads must not be writable by others)
    restart: unless-stopped
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5

  api:
    <<: *app
    command: ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000",
              "--timeout-graceful-shutdown", "20"]
    ports:
      - "${RDMESH_PORT:-8000}:8000"
    networks: [backend, frontend]
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s

  worker:
    <<: *app
    command: ["rdmesh", "worker"]
    init: true
    stop_grace_period: 16m  # >= RDMESH_JOB_TIMEOUT_S: SIGTERM lets the running job finish
    deploy:
      replicas: 2
      resources:
        limits:
          memory: 4g
    healthcheck: *worker-health

  worker-gpu:
    <<: *app
    profiles: [gpu]
    image: rdmesh-gpu:${RDMESH_TAG:-dev}
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    command: ["rdmesh", "worker", "--preset", "official", "--device", "cuda"]
    init: true
    stop_grace_period: 16m
    environment:
      <<: *env
      RDMESH_DEVICE: cuda
      # the official preset's files, read-only, never downloaded (docs/official-path.md)
      RDMESH_OFFICIAL_CHECKPOINTS: /models/rdmesh
      RDMESH_WAN_DIR: /models/wan
      HF_HUB_OFFLINE: "1"
    volumes:
      - storage:/data
      - ${RDMESH_OFFICIAL_HOST_DIR:-../models/R-DMesh}:/models/rdmesh:ro
      - ${RDMESH_WAN_HOST_DIR:-../models/Wan2.2-TI2V-5B-Diffusers}:/models/wan:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck: *worker-health

networks:
  backend:
    internal: true
  frontend: {}

volumes:
  storage: {}
  redis-data: {}
