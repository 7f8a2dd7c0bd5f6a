"""`python -m hypereyes_gateway [--host H] [--port P]`: run the gateway."""

from hypereyes.serving import serve
from hypereyes_gateway.app import create_app
from hypereyes_gateway.auth import KeyConfigError
from hypereyes_gateway.settings import GatewaySettings

if __name__ == "__main__":
    serve("hypereyes_gateway", GatewaySettings, create_app, startup_errors=(KeyConfigError,))
