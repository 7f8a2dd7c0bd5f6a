# One image per service, from this one file: PACKAGE is the workspace member to install
# (with EXTRAS, if it has a server extra), MODULE the one `python -m` runs, PORT and HEALTH
# where it listens and answers liveness (PUBLIC_PORT: a second port it listens on). docker-compose.yml builds every service so, e.g.:
#   docker build --build-arg PACKAGE=hypereyes-gateway --build-arg MODULE=hypereyes_gateway \
#     --build-arg PORT=8080 -t hypereyes-gateway .
# BASE_IMAGE is any Debian-like image with Python 3.11 and its venv module: the official
# one, or one made without a registry by deploy/docker/base-image.sh. Needs BuildKit
# (Docker ≥ 23 by default, or DOCKER_BUILDKIT=1), for the optional build secret
# `ca_bundle`: a CA bundle that pip and uv trust while building (a TLS-inspecting proxy's),
# mounted for the one step that downloads, never written into a layer. That step keeps its
# downloads in a BuildKit cache, shared by the images (each installs much the same).
ARG BASE_IMAGE=python:3.11-slim

# The build stage: uv, and the member's virtual environment with nothing but its locked
# dependencies, installed as plain packages (not editable) so that the environment alone
# is the application.
FROM ${BASE_IMAGE} AS build
ARG PACKAGE
ARG EXTRAS=""
ENV UV_COMPILE_BYTECODE=1 UV_LINK_MODE=copy UV_PYTHON_DOWNLOADS=never UV_PYTHON=python3
WORKDIR /app
COPY pyproject.toml uv.lock .python-version ./
# Every workspace member: uv needs them all to resolve the lock; it installs one.
COPY api api
COPY cli cli
COPY eval eval
COPY gateway gateway
COPY harness harness
COPY services services
COPY tool-adapters tool-adapters
RUN --mount=type=secret,id=ca_bundle --mount=type=cache,target=/root/.cache \
    test -n "$PACKAGE" || { echo "set --build-arg PACKAGE (and MODULE)"; exit 1; }; \
    if [ -s /run/secrets/ca_bundle ]; then \
      export SSL_CERT_FILE=/run/secrets/ca_bundle PIP_CERT=/run/secrets/ca_bundle; \
    fi \
 && python3 -m venv /opt/uv \
 && /opt/uv/bin/pip install --quiet --disable-pip-version-check "uv==0.13.8" \
 && /opt/uv/bin/uv sync --frozen --no-dev --no-editable --package "$PACKAGE" \
      ${EXTRAS:+--extra "$EXTRAS"}

# The service: the base and the environment, run as nobody (by number, which Kubernetes'
# runAsNonRoot can verify). Nothing is written under /app at run time (the bytecode is
# compiled), so the root filesystem may be read-only.
FROM ${BASE_IMAGE}
ARG MODULE
ARG PORT=8080
ARG HEALTH=/healthz
# A second port the service listens on, if it has one (the search adapter's public one).
ARG PUBLIC_PORT=""
ENV PATH=/app/.venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 \
    HOST=0.0.0.0 PORT=$PORT MODULE=$MODULE HEALTH=$HEALTH
RUN test -n "$MODULE" || { echo "set --build-arg MODULE"; exit 1; }
COPY --from=build /app/.venv /app/.venv
USER 65534:65534
EXPOSE $PORT $PUBLIC_PORT
HEALTHCHECK --interval=10s --timeout=3s CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}{os.environ[\"HEALTH\"]}')"
CMD ["sh", "-c", "exec python -m \"$MODULE\""]
