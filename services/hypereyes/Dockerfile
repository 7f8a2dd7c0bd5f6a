# The shared library and the `hypereyes` CLI. Build from the repository root:
#   docker build -f services/hypereyes/Dockerfile -t hypereyes-cli .
FROM python:3.11-slim
COPY --from=ghcr.io/astral-sh/uv:0.13.8 /uv /usr/local/bin/uv
ENV UV_COMPILE_BYTECODE=1 UV_LINK_MODE=copy UV_PYTHON_DOWNLOADS=never PATH=/app/.venv/bin:$PATH
WORKDIR /app
COPY pyproject.toml uv.lock .python-version ./
# Every workspace member: uv needs them all to resolve the lock.
COPY gateway gateway
COPY services services
COPY tool-adapters tool-adapters
RUN uv sync --frozen --no-dev --package hypereyes
USER nobody
ENTRYPOINT ["hypereyes"]
CMD ["--help"]
