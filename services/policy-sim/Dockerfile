# The policy simulator (vLLM's OpenAI API, no model). Build from the repository root:
#   docker build -f services/policy-sim/Dockerfile -t hypereyes-policy-sim .
FROM python:3.11-slim
COPY --from=ghcr.io/astral-sh/uv:0.13.8 /uv /usr/local/bin/uv
ENV UV_COMPILE_BYTECODE=1 UV_LINK_MODE=copy UV_PYTHON_DOWNLOADS=never \
    PATH=/app/.venv/bin:$PATH HOST=0.0.0.0 PORT=8000
WORKDIR /app
COPY pyproject.toml uv.lock .python-version ./
# Every workspace member: uv needs them all to resolve the lock.
COPY gateway gateway
COPY services services
COPY tool-adapters tool-adapters
RUN uv sync --frozen --no-dev --package hypereyes-policy-sim
USER nobody
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}/health')"
CMD ["python", "-m", "hypereyes_policy_sim"]
