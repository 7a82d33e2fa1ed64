# syntax=docker/dockerfile:1
# CPU image of the service: the API (uvicorn) and the workers (`rdmesh worker`) run from it.
# Build from the repository root:  docker build -f docker/Dockerfile -t rdmesh:dev .
# One image serves both roles, so it carries torch (CPU-only wheels, via TORCH_INDEX_URL) for the
# workers; the API process and its upload checker never import it (tested).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG NODE_IMAGE=node:20-bookworm-slim

# The try-it page's three.js, from the npm lock file (served by the API; no CDN at run time).
# Where things live inside the image (build settings, not host paths): the virtual environment, the
# mount point of the storage volume (docker/compose.yaml mounts it there and sets RDMESH_STORAGE_ROOT to
# its storage/ folder), and the scratch directory that compose mounts as a tmpfs.
ARG VENV_DIR=/opt/venv
ARG DATA_DIR=/data
ARG SCRATCH_DIR=/tmp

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
ARG VENV_DIR
RUN python -m venv "$VENV_DIR" \
 && if [ -n "$TORCH_INDEX_URL" ]; then \
      "$VENV_DIR/bin/pip" install --index-url "$TORCH_INDEX_URL" "torch==2.13.0"; \
    fi \
 && "$VENV_DIR/bin/pip" install ".[service]"

FROM ${PYTHON_IMAGE} AS runtime
ARG VENV_DIR
ARG DATA_DIR
ARG SCRATCH_DIR
ENV PATH=${VENV_DIR}/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HOME=${SCRATCH_DIR} \
    XDG_CACHE_HOME=${SCRATCH_DIR}/.cache \
    NUMBA_CACHE_DIR=${SCRATCH_DIR}/numba-cache \
    RDMESH_STORAGE_ROOT=${DATA_DIR}/storage \
    RDMESH_HEALTH_FILE=${SCRATCH_DIR}/rdmesh-worker.alive
COPY --from=build ${VENV_DIR} ${VENV_DIR}
# A named volume mounted on DATA_DIR starts as a copy of this directory, owned by the service user.
RUN groupadd --gid 10001 rdmesh \
 && useradd --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin rdmesh \
 && mkdir -p "$DATA_DIR/storage" \
 && chown -R 10001:10001 "$DATA_DIR"
USER 10001:10001
WORKDIR ${DATA_DIR}
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--timeout-graceful-shutdown", "20"]
