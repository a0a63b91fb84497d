# A stand-in for the redis:7.2 image built from any Debian bookworm image with Debian's
# redis-server 7.0 (no registry needed): what docker-compose.yml uses of the official image is
# `redis-server` and `redis-cli` on PATH, a `redis` user, and /data as the working directory.
#
#   docker build -f deploy/offline/redis.Dockerfile --build-arg BASE=debian:bookworm -t local/redis:7 deploy/offline
ARG BASE=debian:bookworm
FROM ${BASE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends redis-server \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /data && chown redis:redis /data
WORKDIR /data
EXPOSE 6379
CMD ["redis-server", "--dir", "/data"]
