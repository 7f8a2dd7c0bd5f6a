"""The `hypereyes` command: `up` runs the whole stack here, `ask` asks a gateway."""

__version__ = "0.1.0"
