# syntax=docker/dockerfile:1
# CPU image of the service: the API (uvicorn) and the workers (`rdmesh worker`) run from it.
# Build from the repository root:  docker build -f docker/Dockerfile -t rdmesh:dev .
# One image serves both roles, so it carries torch (CPU-only wheels, via TORCH_INDEX_URL) for the
# workers; the API process and its upload checker never import it (tested).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG NODE_IMAGE=node:20-bookworm-slim

# The try-it page's three.js, from the npm lock file (served by the API; no CDN at run time).
FROM ${NODE_IMAGE} AS web
WORKDIR /src/web
COPY web/package.json web/package-lock.json web/install.mjs ./
RUN npm ci --omit=dev --no-audit --no-fund && node install.mjs

FROM ${PYTHON_IMAGE} AS build
# PyTorch's CPU-only wheel index keeps the image small; empty = the default index (CUDA wheels).
ARG TORCH_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model ./model
COPY worker ./worker
COPY service ./service
# the vendored three.js joins the page before install: both ship as the service package's data
COPY --from=web /src/service/static/vendor ./service/static/vendor
RUN python -m venv /opt/venv \
 && if [ -n "$TORCH_INDEX_URL" ]; then \
      /opt/venv/bin/pip install --index-url "$TORCH_INDEX_URL" "torch==2.13.0"; \
    fi \
 && /opt/venv/bin/pip install ".[service]"

FROM ${PYTHON_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HOME=/tmp \
    XDG_CACHE_HOME=/tmp/.cache \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    RDMESH_STORAGE_ROOT=/data/storage \
    RDMESH_HEALTH_FILE=/tmp/rdmesh-worker.alive
COPY --from=build /opt/venv /opt/venv
# A named volume mounted on /data starts as a copy of this directory, owned by the service user.
RUN groupadd --gid 10001 rdmesh \
 && useradd --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin rdmesh \
 && mkdir -p /data/storage \
 && chown -R 10001:10001 /data
USER 10001:10001
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--timeout-graceful-shutdown", "20"]
