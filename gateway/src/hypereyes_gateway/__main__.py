"""`python -m hypereyes_gateway [--host H] [--port P]`: run the gateway (GATEWAY_WORKERS
processes on the one port)."""

from hypereyes.serving import Service
from hypereyes_gateway.app import create_app
from hypereyes_gateway.auth import KeyConfigError
from hypereyes_gateway.settings import GatewaySettings

SERVICE = Service(
    "hypereyes_gateway",
    GatewaySettings,
    create_app,
    startup_errors=(KeyConfigError,),
    processes=lambda settings: settings.GATEWAY_WORKERS,
)
app = SERVICE.app

if __name__ == "__main__":
    SERVICE.serve()
