# A stand-in for python:3.11-slim built from any Debian bookworm image (no registry needed): Debian's
# Python 3.11 with the venv module and `python` on PATH, which is all deploy/Dockerfile asks of
# FORGETFUL_BASE_IMAGE. See docs/deploy.md ("Without a registry").
#
#   docker build -f deploy/offline/python.Dockerfile --build-arg BASE=debian:bookworm -t local/python:3.11 deploy/offline
ARG BASE=debian:bookworm
FROM ${BASE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv python-is-python3 \
 && rm -rf /var/lib/apt/lists/*
