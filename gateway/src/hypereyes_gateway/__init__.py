"""HyperEyes gateway: the public edge. It authenticates, limits and validates requests,
enqueues runs through `hypereyes_orchestrator.client`, and returns or streams them."""

__version__ = "0.1.0"
