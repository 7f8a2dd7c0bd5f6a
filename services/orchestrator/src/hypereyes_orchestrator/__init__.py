"""HyperEyes orchestrator: the ReAct loop (policy turn, parallel tool round, observation)
with budgets and full accounting, run durably by workers on a Redis stream."""

__version__ = "0.1.0"
