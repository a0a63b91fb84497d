# forgetful service image (CPU). Used by every Ray container in docker-compose.yml, and usable as
# the image of a real Ray cluster (deploy/ray/cluster.yaml), so that a job's entrypoint finds the
# same Python and the same `forgetful` on every node.
#
#   docker build -f deploy/Dockerfile -t forgetful:local .
#
# Both builders work (BuildKit, and the engine's classic builder that `docker compose` falls back
# to without buildx), so the file uses no BuildKit-only syntax.
#
# Build arguments (all optional):
#   FORGETFUL_BASE_IMAGE  a Python 3.11 image with `python` on PATH and the venv module
#                         (default python:3.11-slim; any Debian bookworm image with python3-venv
#                         and python-is-python3 works too)
#   TORCH_INDEX_URL       where torch 2.13.0 comes from (default: PyTorch's CPU index)
#   OFFLINE               1: install only from the wheels in deploy/wheels/ (no index is asked);
#                         0 (default): the indexes, with deploy/wheels/ searched too
ARG FORGETFUL_BASE_IMAGE=python:3.11-slim

# -- install: a virtual environment with torch, forgetful and its dependencies ------------------
FROM ${FORGETFUL_BASE_IMAGE} AS install
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG OFFLINE=0
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PATH=/opt/forgetful/bin:$PATH
RUN python -m venv /opt/forgetful
# Local wheels (see deploy/wheels/README.md). This stage is thrown away, so they never reach the
# final image.
COPY deploy/wheels/ /wheels/
# torch first, from the CPU index and pinned: installing the package afterwards finds the pin
# satisfied and never pulls the (much larger) CUDA build from PyPI.
RUN if [ "$OFFLINE" = 1 ]; then \
      pip install torch==2.13.0 --no-index --find-links /wheels; \
    else \
      pip install torch==2.13.0 --index-url "$TORCH_INDEX_URL" --find-links /wheels; \
    fi
# The dependencies, read from pyproject.toml: this layer is rebuilt only when they change, not
# on every edit of the sources.
COPY pyproject.toml /tmp/pyproject.toml
RUN python -c "import tomllib; p = tomllib.load(open('/tmp/pyproject.toml', 'rb')); \
print('\n'.join(p['project']['dependencies'] + p['build-system']['requires']))" \
      > /tmp/requirements.txt \
 && if [ "$OFFLINE" = 1 ]; then set -- --no-index; else set --; fi \
 && pip install "$@" --find-links /wheels -r /tmp/requirements.txt \
 && python -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"

# -- the image: the same base, the environment, then forgetful itself ---------------------------
FROM ${FORGETFUL_BASE_IMAGE}
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/forgetful/bin:$PATH
COPY --from=install /opt/forgetful /opt/forgetful
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protos/ protos/
COPY services/ services/
# Every dependency is in the environment already (setuptools, the build backend, too), so this
# needs no index in either mode.
RUN pip install --no-deps --no-build-isolation --no-index . \
 && python -c "import torch, forgetful; assert torch.__version__.startswith('2.13.0'), torch.__version__"
COPY deploy/ray/ deploy/ray/

# Run as an unprivileged user. /results and /tmp/ray are created here, owned by that user, so the
# named volumes compose mounts there start with the right owner.
RUN useradd --create-home --uid 1000 forgetful \
 && mkdir -p /results /tmp/ray \
 && chown -R forgetful:forgetful /results /tmp/ray /app
USER forgetful

# 8265 dashboard/job API, 6379 Ray GCS, 8080 Ray metrics, 9400 forgetful run metrics.
EXPOSE 8265 6379 8080 9400
CMD ["forgetful", "--help"]
