"""`python -m loadtests` (`make loadtest SCENARIO=…`): build the images, start the stack
with a latency profile (or aim at --base-url), record into a real Prometheus, run k6, then
report what the system's own series say. Exits non-zero when an SLO or a check broke."""

import argparse
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from hypereyes_harness.supervisor import cpu_seconds
from loadtests import report
from loadtests.mosaics import build
from loadtests.profiles import PROFILES
from loadtests.prometheus import prometheus, wait_fresh
from loadtests.stack import Stack, local_stack

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
K6 = ROOT / ".tools" / "bin" / "k6"
SCRIPTS = ("ask", "stream", "chat", "sessions")
SCENARIOS = ("smoke", "steady", "ramp", "burst", "soak")


def parse(argv: list[str] | None) -> argparse.Namespace:
    """The flags; the profile's defaults filled in where a flag is not given."""
    parser = argparse.ArgumentParser(prog="python -m loadtests", description=__doc__)
    parser.add_argument("--scenario", choices=SCENARIOS, default="smoke")
    parser.add_argument(
        "--script", default="ask", help=f"{', '.join(SCRIPTS)}, several (a,b) or all"
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="h100")
    parser.add_argument("--rate", type=float, help="asks/s of steady, soak, burst's baseline")
    parser.add_argument("--duration", help="steady's or soak's length (k6: 2m, 30m)")
    parser.add_argument("--ramp-rates", help="ramp's arrival rates, comma-separated")
    parser.add_argument("--stage-s", type=int, help="how long ramp holds each rate")
    parser.add_argument("--slo-e2e-p95-ms", type=int, help="the SLO (default: the profile's)")
    parser.add_argument("--bad-share", type=float, default=0.0, help="share of bad requests")
    parser.add_argument("--resume-share", type=float, help="stream.js: share dropped, resumed")
    parser.add_argument("--drop-after-ms", type=int, help="stream.js: when a drop happens")
    parser.add_argument(
        "--run-timeout-s", type=float, help="the asks' options.timeout_s (300): their deadline"
    )
    parser.add_argument("--workers", type=int, default=2, help="orchestrator workers")
    parser.add_argument("--gateway-workers", type=int, default=1, help="gateway processes")
    parser.add_argument(
        "--mosaics", type=int, help="distinct mosaics, asked about in turn (1000; smoke: 16)"
    )
    parser.add_argument("--base-url", help="load this gateway instead of a local stack")
    parser.add_argument("--api-keys", help="its keys, comma-separated (with --base-url)")
    parser.add_argument("--prometheus-url", help="its Prometheus (remote write, the report)")
    parser.add_argument("--no-prometheus", action="store_true", help="record nowhere but k6")
    parser.add_argument("--results", type=Path, default=ROOT / ".loadtest" / "results")
    parser.add_argument("--warmup-s", type=float, default=300, help="soak: before memory counts")
    args = parser.parse_args(argv)
    if args.base_url and not args.api_keys:
        parser.error("--base-url needs --api-keys")
    profile = PROFILES[args.profile]
    args.ramp_rates = args.ramp_rates or profile.ramp_rates
    args.stage_s = args.stage_s or profile.stage_s
    args.slo_e2e_p95_ms = args.slo_e2e_p95_ms or profile.slo_e2e_p95_ms
    args.drop_after_ms = args.drop_after_ms or profile.drop_after_ms
    return args


def k6_env(
    args: argparse.Namespace, base_url: str, keys: list[str], manifest: Path
) -> dict[str, str]:
    profile = PROFILES[args.profile]
    env = {
        "SCENARIO": args.scenario,
        "BASE_URL": base_url,
        "API_KEYS": ",".join(keys),
        "IMAGES": str(manifest.resolve()),
        "RESULTS_DIR": str(args.results.resolve()),
        "SLO_E2E_P95_MS": str(args.slo_e2e_p95_ms),
        "EXPECTED_RUN_S": str(profile.expected_run_s),
        "RAMP_RATES": args.ramp_rates,
        "STAGE_S": str(args.stage_s),
        "BAD_SHARE": str(args.bad_share),
        "DROP_AFTER_MS": str(args.drop_after_ms),
    }
    optional = {
        "RATE": args.rate,
        "DURATION": args.duration,
        "RESUME_SHARE": args.resume_share,
        "RUN_TIMEOUT_S": args.run_timeout_s,
    }
    env |= {name: str(value) for name, value in optional.items() if value is not None}
    return env


def run_k6(args: argparse.Namespace, env: dict[str, str], remote_write: str | None) -> int:
    if not K6.exists():
        raise SystemExit(f"{K6} is missing: `make k6` installs it")
    argv = [str(K6), "run", "--quiet"]
    extra = {"K6_NO_USAGE_REPORT": "true"}
    if remote_write:
        argv += [
            "--out",
            "experimental-prometheus-rw",
            "--tag",
            f"testid={args.script}-{args.scenario}",
        ]
        extra |= {
            "K6_PROMETHEUS_RW_SERVER_URL": remote_write,
            "K6_PROMETHEUS_RW_TREND_STATS": "p(50),p(95),p(99),max",
            "K6_PROMETHEUS_RW_PUSH_INTERVAL": "5s",
        }
    argv.append(str(HERE / f"{args.script}.js"))
    args.results.mkdir(parents=True, exist_ok=True)
    return subprocess.run(
        argv, check=False, env={**os.environ, **extra, **env}, cwd=ROOT
    ).returncode


def _cpu(stack: Stack | None) -> dict[str, float]:
    """CPU seconds so far of every process of the stack, Redis's and k6's (once exited)."""
    used = {"k6": report.children_cpu()}
    if stack is not None:
        used |= {name: cpu_seconds(proc.popen.pid) for name, proc in stack.processes.items()}
        used["redis"] = report.redis_cpu(stack.redis_url)
    return used


@contextlib.contextmanager
def recording(args: argparse.Namespace, stack: Stack | None) -> Iterator[str | None]:
    """The Prometheus the run records into: given, started for the local stack, or none."""
    if args.no_prometheus:
        yield None
    elif args.prometheus_url:
        yield args.prometheus_url.rstrip("/")
    elif stack is not None:
        with prometheus(stack.ports) as running:
            yield running.url
    else:
        yield None


def scripts(names: str) -> list[str]:
    chosen = list(SCRIPTS) if names == "all" else names.split(",")
    unknown = sorted(set(chosen) - set(SCRIPTS))
    if unknown:
        raise SystemExit(
            f"--script: no {', '.join(unknown)}; the scripts: {', '.join(SCRIPTS)}, all"
        )
    return chosen


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    chosen = scripts(args.script)
    mosaics = args.mosaics or (16 if args.scenario == "smoke" else 1000)
    manifest = build(ROOT / ".loadtest" / "images", mosaics)
    profile = PROFILES[args.profile]
    failures = []
    with contextlib.ExitStack() as scope:
        stack = None
        if args.base_url:
            base_url, keys = args.base_url.rstrip("/"), args.api_keys.split(",")
            print(f"loading {base_url}", flush=True)
        else:
            print(f"starting the stack: profile {profile.name} ({profile.description})", flush=True)
            stack = scope.enter_context(
                local_stack(profile, workers=args.workers, gateway_workers=args.gateway_workers)
            )
            base_url, keys = stack.gateway, stack.keys
        prom = scope.enter_context(recording(args, stack))
        for script in chosen:
            one = argparse.Namespace(**vars(args) | {"script": script})
            if not run(one, stack, prom, k6_env(one, base_url, keys, manifest)):
                failures.append(script)
    if failures:
        print(f"loadtest: {', '.join(failures)} broke an SLO or a check", file=sys.stderr)
    return 1 if failures else 0


def run(
    args: argparse.Namespace, stack: Stack | None, prom: str | None, env: dict[str, str]
) -> bool:
    """One script's k6 run and the system's report on it; whether everything held."""
    before = _cpu(stack)
    started = time.time()
    status = run_k6(args, env, f"{prom}/api/v1/write" if prom else None)
    finished = time.time()
    cpu = {name: used - before[name] for name, used in _cpu(stack).items()}
    if prom is not None:
        wait_fresh(prom, finished)
    system = report.system(prom, started, finished, cpu, args)
    (args.results / f"{args.script}-{args.scenario}.system.md").write_text(system.markdown)
    print(system.markdown, flush=True)
    if not system.ok:
        print(f"loadtest: {system.problem}", file=sys.stderr)
    return status == 0 and system.ok


if __name__ == "__main__":
    sys.exit(main())
