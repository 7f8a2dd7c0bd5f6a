"""A real Prometheus for the load tests: deploy/prometheus/prometheus.yml and its rules,
each target a local process, with the remote-write receiver on for k6's
`experimental-prometheus-rw` output; and the queries the report asks it."""

import contextlib
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import yaml

from hypereyes_harness.supervisor import Process, free_port, wait_until

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "prometheus"
CONFIG = DEPLOY / "prometheus.yml"


def binary() -> str:
    found = shutil.which("prometheus")
    if found is None:
        raise RuntimeError(
            "`prometheus` is not on PATH: the load tests record into a real Prometheus "
            "(Debian/Ubuntu: apt-get install prometheus; `make loadtest` installs it)"
        )
    return found


def rule_files() -> list[Path]:
    return sorted([*(DEPLOY / "rules").glob("*.yml"), *(DEPLOY / "rules").glob("*.yaml")])


def local_config(ports: Mapping[str, Sequence[int]], interval_s: float = 1) -> dict[str, Any]:
    """deploy/prometheus/prometheus.yml with each target host's processes on this machine
    (`ports`: compose service name -> their ports; hosts not running dropped), scraped every
    `interval_s`, the rule files by absolute path."""
    document: dict[str, Any] = yaml.safe_load(CONFIG.read_text())
    every = f"{interval_s:g}s"
    document["global"] = {
        "scrape_interval": every,
        "scrape_timeout": every,
        "evaluation_interval": every,
    }
    document["rule_files"] = [str(path.resolve()) for path in rule_files()]
    for job in document["scrape_configs"]:
        groups = job.pop("static_configs", [])
        for dns in job.pop("dns_sd_configs", []):
            groups.append({"targets": [f"{name}:{dns['port']}" for name in dns["names"]]})
        job["static_configs"] = []
        for group in groups:
            hosts = (target.rpartition(":")[0] for target in group["targets"])
            local = [f"127.0.0.1:{port}" for host in hosts for port in ports.get(host, ())]
            if local:  # labels (`server`) kept
                job["static_configs"].append({**group, "targets": local})
    document["scrape_configs"] = [
        job for job in document["scrape_configs"] if job["static_configs"]
    ]
    return document


@dataclass(frozen=True)
class Running:
    url: str
    process: Process


@contextlib.contextmanager
def prometheus(ports: Mapping[str, Sequence[int]], interval_s: float = 1) -> Iterator[Running]:
    """A Prometheus scraping `ports` (see `local_config`) once each target has been scraped,
    receiving remote writes."""
    directory = Path(tempfile.mkdtemp(prefix="hx-prometheus-"))
    config = local_config(ports, interval_s)
    path = directory / "prometheus.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    port = free_port()
    proc = Process(
        "prometheus",
        [
            binary(),
            f"--config.file={path}",
            f"--storage.tsdb.path={directory / 'data'}",
            f"--web.listen-address=127.0.0.1:{port}",
            "--web.enable-remote-write-receiver",
        ],
        cwd=directory,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        proc.wait_healthy(f"{url}/-/ready", timeout_s=20)
        jobs = config["scrape_configs"]
        wait_scraped(url, sum(len(g["targets"]) for job in jobs for g in job["static_configs"]))
        yield Running(url, proc)
    finally:
        proc.stop()
        shutil.rmtree(directory, ignore_errors=True)


def wait_scraped(url: str, targets: int, timeout_s: float = 30) -> None:
    """Until every target has been scraped once (each `up` is 1)."""

    def scraped() -> bool:
        return sum(value for _, value in query(url, "up")) >= targets

    wait_until(scraped, timeout_s=timeout_s, what=f"Prometheus to scrape {targets} targets")


def wait_fresh(url: str, after: float, timeout_s: float = 30) -> None:
    """Until every target has been scraped since `after` (a Unix time)."""

    def fresh() -> bool:
        return all(value > after for _, value in query(url, "timestamp(up)"))

    wait_until(fresh, timeout_s=timeout_s, what="Prometheus to scrape after the run")


def query(url: str, expr: str, at: float | None = None) -> list[tuple[dict[str, str], float]]:
    """An instant query: each series' labels and value."""
    params: dict[str, str | float] = {"query": expr}
    if at is not None:
        params["time"] = at
    response = httpx.get(f"{url}/api/v1/query", params=params, timeout=30)
    response.raise_for_status()
    body = response.json()
    if body.get("status") != "success":
        raise RuntimeError(f"Prometheus refused {expr!r}: {body.get('error')}")
    return [(series["metric"], float(series["value"][1])) for series in body["data"]["result"]]
