# Redis from Debian's package, on our base: for machines that reach no image registry
# (compose's Redis is the official image). docker-compose.hostnet.yml builds it; it runs
# deploy/redis/start.sh as compose's does, as the package's own user `redis`.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      redis-server redis-tools >/dev/null \
 && rm -rf /var/lib/apt/lists/* \
 && install -d -o redis -g redis /data
WORKDIR /data
USER redis
CMD ["redis-server"]
