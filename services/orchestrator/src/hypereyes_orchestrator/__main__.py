"""`python -m hypereyes_orchestrator [--host H] [--port P]`: run a worker.

The worker executes runs from Redis; its HTTP port serves `/healthz`, `/readyz` and
`/metrics`. One-shot runs and the SFT export: `python -m hypereyes_orchestrator.cli`.
"""

from hypereyes.serving import Service
from hypereyes_orchestrator.app import create_app
from hypereyes_orchestrator.settings import OrchestratorSettings

if __name__ == "__main__":
    Service("hypereyes_orchestrator", OrchestratorSettings, create_app).serve()
