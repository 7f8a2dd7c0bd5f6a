"""`python -m hypereyes_policy_sim [--host H] [--port P]`: run the policy simulator."""

from hypereyes.serving import Service
from hypereyes_policy_sim.app import create_app
from hypereyes_policy_sim.settings import SimSettings

if __name__ == "__main__":
    Service(
        "hypereyes_policy_sim",
        SimSettings,
        create_app,
        startup_errors=(ValueError, OSError),
        uses_redis=False,
    ).serve()
