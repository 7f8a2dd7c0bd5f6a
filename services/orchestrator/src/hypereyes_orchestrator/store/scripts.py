"""The store's Lua scripts, each in a `.lua` file of `scripts/` (its keys, arguments and
reply in its first lines), put together here with what they share: the Redis server's
clock (`now`), the function that ends a run (`finish_run.lua`), the workers a run was
taken from (`taken_from.lua`), and the layout's constants."""

from importlib.resources import files

from hypereyes.redis_client import LUA_NOW_MS
from hypereyes_orchestrator.store.keys import BUCKET_MS, DRAIN_WINDOW_MS, FINISHED, LIVE


def _lua(name: str) -> str:
    return files(__package__).joinpath("scripts", f"{name}.lua").read_text(encoding="utf-8")


def _local(name: str, value: str | int) -> str:
    """A constant of ours as a Lua local (our strings hold no quote or backslash)."""
    return f"local {name} = {value if isinstance(value, int) else repr(value)}\n"


_FINISH_RUN = LUA_NOW_MS + _local("LIVE", LIVE) + _lua("finish_run")
_TAKEN_FROM = _lua("taken_from")

SUBMIT = LUA_NOW_MS + _lua("submit")
BIND = _lua("bind")
START = LUA_NOW_MS + _TAKEN_FROM + _lua("start")
REFUND = _TAKEN_FROM + _lua("refund")
CHECKPOINT = _lua("checkpoint")
EMIT = _local("LIVE", LIVE) + _lua("emit")
RELEASE = _lua("release")
KEEP = _lua("keep")
FINISH = _FINISH_RUN + _lua("finish")
CANCEL = _FINISH_RUN + _lua("cancel")
SETTLE = _FINISH_RUN + _lua("settle")
ADMISSION = (
    LUA_NOW_MS
    + _local("FINISHED", FINISHED)
    + _local("BUCKET_MS", BUCKET_MS)
    + _local("DRAIN_WINDOW_MS", DRAIN_WINDOW_MS)
    + _lua("admission")
)
