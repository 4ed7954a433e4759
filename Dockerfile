# The WM-VAE model server: `wmvae serve` on the checkpoints mounted at /models.
#
#   docker build -t wmvae-server .
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:50051:50051 -v "$PWD/runs:/models:ro" wmvae-server
#
# CUDA: --build-arg BASE_IMAGE=nvidia/cuda:12.4.1-runtime-ubuntu22.04 \
#       --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
# (a base image without Python gets python3 from apt below). See server/README.md.
#
# Behind a private package index (or offline, from a wheel folder): pass pip's own settings as
# build args, --build-arg PIP_INDEX_URL=... / PIP_EXTRA_INDEX_URL / PIP_FIND_LINKS / PIP_CERT /
# PIP_CONSTRAINT, and --build-arg TORCH_INDEX= (empty) to take torch from those indexes too.
# scripts/check_image.sh does this from the build machine's pip configuration.

ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# pip reads these from the environment of each RUN; unset unless given (build args only, not
# kept in the image).
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_CERT
ARG PIP_CONSTRAINT

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# CUDA base images have no Python; python:*-slim has one (then this only adds the venv module).
RUN if ! command -v python3 >/dev/null 2>&1 || ! python3 -c "import venv, ensurepip" 2>/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends python3 python3-venv python3-pip \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv "$VIRTUAL_ENV"

# torch first, from the chosen index, so that the project's loose torch>=2.3 does not pull
# another build; its own layer, so that code changes do not reinstall it.
RUN if [ -n "${TORCH_INDEX}" ]; then pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"; \
    else pip install "torch==${TORCH_VERSION}"; fi

WORKDIR /app
COPY pyproject.toml README.md ./
COPY wmvae ./wmvae
COPY server ./server
COPY client ./client
COPY sim_runner ./sim_runner
COPY protos ./protos
RUN pip install . && useradd --system --uid 10001 --no-create-home wmvae

USER wmvae
EXPOSE 8000 50051
# /readyz needs no token even when the server has one.
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)" || exit 1

# 0.0.0.0 is the container's own interface: published ports must reach the server.
# A token file can be given with -e WMVAE_TOKEN_FILE=/run/secrets/... (or --token-file).
ENTRYPOINT ["wmvae", "serve", "--checkpoint", "/models", "--host", "0.0.0.0", "--http-port", "8000", "--grpc-port", "50051"]
CMD []
