# A stand-in for the prom/prometheus image built from any Debian bookworm image with Debian's
# prometheus 2.42 (no registry needed): the same entrypoint (`prometheus`, flags from the compose
# command), `wget` for the health check, an unprivileged user and /prometheus as its data folder.
#
#   docker build -f deploy/offline/prometheus.Dockerfile --build-arg BASE=debian:bookworm -t local/prometheus:2 deploy/offline
ARG BASE=debian:bookworm
FROM ${BASE}
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends prometheus wget \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /prometheus && chown nobody:nogroup /prometheus
USER nobody
WORKDIR /prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
