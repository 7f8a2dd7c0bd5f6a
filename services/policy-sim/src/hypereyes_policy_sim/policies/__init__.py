"""The simulator's policies: what the "model" says next, given the conversation so far."""

from typing import Protocol

from hypereyes.openai_chat import VLLMChatRequest


class PolicyError(ValueError):
    """The request can't be answered by this policy (a 400, with this message)."""


class Policy(Protocol):
    def next_turn(self, request: VLLMChatRequest) -> str:
        """The assistant's next turn, in the HyperEyes action format."""
        ...
