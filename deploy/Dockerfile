# forgetful service image (CPU). Used by every Ray container in docker-compose.yml, and usable as
# the image of a real Ray cluster (deploy/ray/cluster.yaml), so that a job's entrypoint finds the
# same Python and the same `forgetful` on every node.
#
#   docker build -f deploy/Dockerfile -t forgetful:local .
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

# torch first, from the CPU index and pinned: installing the package afterwards finds the pin
# satisfied and never pulls the (much larger) CUDA build from PyPI.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
# Metadata and sources before the rest, so editing docs or deploy files keeps the install layer.
COPY pyproject.toml README.md ./
COPY protos/ protos/
COPY services/ services/
RUN pip install . && python -c "import torch, forgetful; assert torch.__version__.startswith('2.13.0')"
COPY deploy/ deploy/

# Run as an unprivileged user. /results and /tmp/ray are created here, owned by that user, so the
# named volumes compose mounts there start with the right owner.
RUN useradd --create-home --uid 1000 forgetful \
 && mkdir -p /results /tmp/ray \
 && chown -R forgetful:forgetful /results /tmp/ray /app
USER forgetful

# 8265 dashboard/job API, 6379 Ray GCS, 8080 Ray metrics, 9400 forgetful run metrics.
EXPOSE 8265 6379 8080 9400
CMD ["forgetful", "--help"]
