"""A private Redis Cluster of real redis-server processes: primaries only, slots split
evenly, formed with CLUSTER MEET and ADDSLOTSRANGE (what `redis-cli --cluster create`
does, without needing redis-cli). Each node is durable as `RedisServer` is (append-only,
fsynced every second), and a node killed and started again rejoins with its slots."""

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import redis
from redis.crc import key_slot

from hypereyes_harness.supervisor import Process, free_port, redis_server_binary, wait_until

SLOTS = 16384


class ClusterServers:
    """`primaries` nodes in `folder`; `url` reaches the cluster through its first node."""

    def __init__(
        self,
        folder: Path,
        primaries: int = 3,
        log_dir: Path | None = None,
        *,
        node_args: Sequence[str] = (),
        admin_password: str | None = None,
    ) -> None:
        """`node_args`: more of redis-server's flags for every node (ACL users);
        `admin_password`: the default user's, which forms the cluster."""
        self.folder = folder
        self.node_args = list(node_args)
        self.admin_password = admin_password
        self.log_dir = log_dir
        self.ports = [free_port() for _ in range(primaries)]
        # Each bus on a free port of its own: by default it is the port + 10000, past
        # 65535 for many a free port.
        self.buses = [free_port() for _ in range(primaries)]
        self.urls = [f"redis://127.0.0.1:{port}/0" for port in self.ports]
        self.url = self.urls[0]
        self._procs: dict[int, Process] = {}

    def start(self) -> None:
        """Start the nodes not running; the first time, form the cluster."""
        formed = any(self._procs)
        for port, bus in zip(self.ports, self.buses, strict=True):
            if port not in self._procs or not self._procs[port].alive():
                self._procs[port] = self._node(port, bus)
        clients = [
            redis.Redis(host="127.0.0.1", port=port, password=self.admin_password)
            for port in self.ports
        ]
        try:
            for port, client in zip(self.ports, clients, strict=True):
                wait_until(self._pings(port, client), timeout_s=15, what="a cluster node")
            if not formed:
                self._form(clients)
            wait_until(
                lambda: all(_formed(c, len(clients)) for c in clients),
                timeout_s=30,
                what="the cluster to be whole",
                interval_s=0.1,
            )
        finally:
            for client in clients:
                client.close()

    def node_of(self, key: str) -> int:
        """Which node holds `key` (each holds an even range of the slots)."""
        return key_slot(key.encode()) * len(self.ports) // SLOTS

    def kill(self, node: int = 0) -> None:
        """SIGKILL one node, as in a crash: what was not yet fsynced is lost."""
        self._procs[self.ports[node]].kill()

    def stop(self) -> None:
        for proc in self._procs.values():
            proc.stop()

    def _form(self, clients: list[redis.Redis]) -> None:
        for i, client in enumerate(clients):
            first, last = SLOTS * i // len(clients), SLOTS * (i + 1) // len(clients) - 1
            client.execute_command("CLUSTER ADDSLOTSRANGE", first, last)  # type: ignore[no-untyped-call]
        for port, bus in zip(self.ports[1:], self.buses[1:], strict=True):
            clients[0].execute_command("CLUSTER MEET", "127.0.0.1", port, bus)  # type: ignore[no-untyped-call]

    def _node(self, port: int, bus: int) -> Process:
        folder = self.folder / str(port)
        folder.mkdir(parents=True, exist_ok=True)
        argv = [redis_server_binary(), "--port", str(port), "--bind", "127.0.0.1"]
        argv += ["--dir", str(folder), "--save", ""]
        argv += ["--appendonly", "yes", "--appendfsync", "everysec"]
        argv += ["--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf"]
        argv += ["--cluster-port", str(bus), "--cluster-node-timeout", "2000"]
        # A node down takes only its own slots' keys with it, not the whole cluster's.
        argv += ["--cluster-require-full-coverage", "no", *self.node_args]
        return Process(f"redis-cluster-{port}", argv, log_dir=self.log_dir)

    def _pings(self, port: int, client: redis.Redis) -> Callable[[], bool]:
        def ping() -> bool:
            proc = self._procs[port]
            if not proc.alive():
                raise RuntimeError(f"redis-server exited:\n{proc.log()[-2000:]}")
            with contextlib.suppress(redis.ConnectionError):
                return bool(client.ping())
            return False

        return ping


@contextlib.contextmanager
def redis_cluster(primaries: int = 3) -> Iterator[list[str]]:
    """A cluster of `primaries` nodes in a temporary folder; yields their URLs."""
    folder = Path(tempfile.mkdtemp(prefix="hx-redis-cluster-"))
    servers = ClusterServers(folder, primaries)
    try:
        servers.start()
        yield servers.urls
    finally:
        servers.stop()
        shutil.rmtree(folder, ignore_errors=True)


def _formed(client: redis.Redis, primaries: int) -> bool:
    """Whether the node knows every node and who serves every slot: with
    `cluster-require-full-coverage no` its state is "ok" before it has heard of the others'
    slots (a command for one of them then fails "Hash slot not served")."""
    info = client.cluster("INFO")
    return (
        info["cluster_state"] == "ok"
        and int(info["cluster_known_nodes"]) == primaries
        and int(info["cluster_slots_assigned"]) == SLOTS
    )
