# The stack on the host's network, from images built without a registry: an override of
# docker-compose.yml for its tests (make test-containers) and for machines that reach no
# image registry. Every built image starts from BASE_IMAGE (deploy/docker/base-image.sh
# makes one), Redis is Debian's on that base, and the builds download over the host's
# network, trusting HYPEREYES_CA_BUNDLE (a build secret, in no layer). Each service listens
# on 127.0.0.1 at its own port, so several stacks share one host.
#
#   export BASE_IMAGE=$(bash deploy/docker/base-image.sh)
#   docker compose -f docker-compose.yml -f docker-compose.hostnet.yml build
#   docker compose -f docker-compose.yml -f docker-compose.hostnet.yml up -d --wait gateway
#
# The service names do not resolve on the host's network: the URLs name 127.0.0.1 and the
# ports below. One orchestrator worker (replicas would share its port). Only the serving
# path runs: the observability images come from a registry, so nothing waits on them and
# no span is exported.

x-local-build: &local-build
  network: host
  args:
    BASE_IMAGE: ${BASE_IMAGE:?set BASE_IMAGE (bash deploy/docker/base-image.sh prints one)}
  secrets: [ca_bundle]

x-redis-url: &redis-url redis://hypereyes:${REDIS_PASSWORD:?set REDIS_PASSWORD}@127.0.0.1:${REDIS_PORT:-6379}/0

services:
  redis:
    image: hypereyes-redis:local
    pull_policy: never
    build:
      context: .
      dockerfile: deploy/docker/redis.Dockerfile
      network: host
      args:
        BASE_IMAGE: ${BASE_IMAGE:?set BASE_IMAGE (bash deploy/docker/base-image.sh prints one)}
    network_mode: host
    command: ["--bind", "127.0.0.1"]
    environment:
      REDIS_PORT: ${REDIS_PORT:-6379}

  gateway:
    image: hypereyes-gateway:local
    pull_policy: never
    build: *local-build
    network_mode: host
    ports: !reset []
    environment:
      HOST: 127.0.0.1
      PORT: ${GATEWAY_PORT:-8080}
      REDIS_URL: *redis-url
      OTEL_EXPORTER_OTLP_ENDPOINT: ""
    depends_on: !override
      redis:
        condition: service_healthy
      orchestrator:
        condition: service_healthy

  orchestrator:
    image: hypereyes-orchestrator:local
    pull_policy: never
    build: *local-build
    network_mode: host
    environment:
      HOST: 127.0.0.1
      PORT: ${ORCHESTRATOR_PORT:-8091}
      REDIS_URL: *redis-url
      POLICY_URL: http://127.0.0.1:${POLICY_PORT:-8000}/v1
      SEARCH_URL: http://127.0.0.1:${SEARCH_PORT:-8090}
      OTEL_EXPORTER_OTLP_ENDPOINT: ""
    depends_on: !override
      redis:
        condition: service_healthy
      search-adapter:
        condition: service_healthy
      policy-sim:
        condition: service_healthy
    deploy:
      replicas: 1

  search-adapter:
    image: hypereyes-search-adapter:local
    pull_policy: never
    build: *local-build
    network_mode: host
    ports: !reset []
    environment:
      HOST: 127.0.0.1
      PORT: ${SEARCH_PORT:-8090}
      SEARCH_PUBLIC_HOST: 127.0.0.1
      SEARCH_PUBLIC_PORT: ${SEARCH_PUBLIC_PORT:-8089}
      PUBLIC_BASE_URL: http://127.0.0.1:${SEARCH_PUBLIC_PORT:-8089}
      REDIS_URL: *redis-url
      OTEL_EXPORTER_OTLP_ENDPOINT: ""
    depends_on: !override
      redis:
        condition: service_healthy

  policy-sim:
    image: hypereyes-policy-sim:local
    pull_policy: never
    build: *local-build
    network_mode: host
    environment:
      HOST: 127.0.0.1
      PORT: ${POLICY_PORT:-8000}
      OTEL_EXPORTER_OTLP_ENDPOINT: ""

secrets:
  ca_bundle:
    file: ${HYPEREYES_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
