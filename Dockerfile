# One image per service, from this one file: PACKAGE is the workspace member to install
# (with EXTRAS, if it has a server extra), MODULE the one `python -m` runs, PORT and HEALTH
# where it listens and answers liveness. docker-compose.yml builds every service so, e.g.:
#   docker build --build-arg PACKAGE=hypereyes-gateway --build-arg MODULE=hypereyes_gateway \
#     --build-arg PORT=8080 -t hypereyes-gateway .
FROM python:3.11-slim
COPY --from=ghcr.io/astral-sh/uv:0.13.8 /uv /usr/local/bin/uv
ARG PACKAGE
ARG MODULE
ARG EXTRAS=""
ARG PORT=8080
ARG HEALTH=/healthz
ENV UV_COMPILE_BYTECODE=1 UV_LINK_MODE=copy UV_PYTHON_DOWNLOADS=never \
    PATH=/app/.venv/bin:$PATH HOST=0.0.0.0 PORT=$PORT MODULE=$MODULE HEALTH=$HEALTH
WORKDIR /app
COPY pyproject.toml uv.lock .python-version ./
# Every workspace member: uv needs them all to resolve the lock; it installs one.
COPY cli cli
COPY eval eval
COPY gateway gateway
COPY services services
COPY tool-adapters tool-adapters
RUN test -n "$PACKAGE" -a -n "$MODULE" || { echo "set --build-arg PACKAGE and MODULE"; exit 1; } \
 && uv sync --frozen --no-dev --package "$PACKAGE" ${EXTRAS:+--extra "$EXTRAS"}
USER nobody
EXPOSE $PORT
HEALTHCHECK --interval=10s --timeout=3s CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}{os.environ[\"HEALTH\"]}')"
CMD ["sh", "-c", "exec python -m \"$MODULE\""]
