"""The `hypereyes` command: `up` runs the stack here, `ask` asks it a question, `eval`
evaluates a deployment on a benchmark."""

import argparse
import os
import sys
from pathlib import Path

from hypereyes_cli import evaluate
from hypereyes_cli.ask import AskError, api_key, ask
from hypereyes_cli.up import Ports, up


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="hypereyes", description="HyperEyes Serve")
    commands = parser.add_subparsers(dest="command", required=True)
    up_parser = commands.add_parser(
        "up",
        help="run the stack on this machine",
        description='Each flag moves one port; `make up UP_ARGS="--gateway-port 18080"` '
        "passes them.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    up_parser.add_argument("--host", default="127.0.0.1", help="interface to listen on")
    defaults = Ports()
    up_parser.add_argument(
        "--search-port", type=int, default=defaults.search, help="the search adapter's"
    )
    up_parser.add_argument(
        "--search-public-port",
        type=int,
        default=defaults.search_public,
        help="the search adapter's public listener (signed images, for SerpAPI)",
    )
    up_parser.add_argument(
        "--policy-port", type=int, default=defaults.policy, help="policy-sim's (unless POLICY_URL)"
    )
    up_parser.add_argument(
        "--worker-port", type=int, default=defaults.worker, help="the first worker's metrics"
    )
    up_parser.add_argument(
        "--gateway-port", type=int, default=defaults.gateway, help="the gateway's: the API"
    )
    up_parser.add_argument(
        "--workers",
        type=evaluate.positive,
        default=1,
        help="orchestrator worker processes, on the ports from --worker-port on",
    )
    up_parser.add_argument(
        "--gateway-workers",
        type=evaluate.positive,
        default=1,
        help="gateway processes, all on --gateway-port",
    )
    ask_parser = commands.add_parser(
        "ask", help="ask the gateway a question (about images, or none), and watch the run live"
    )
    ask_parser.add_argument("image", type=Path, nargs="*", help="image files (none: text only)")
    ask_parser.add_argument("question", help="the question, quoted")
    ask_parser.add_argument(
        "--url",
        default=os.environ.get("HYPEREYES_URL", "http://127.0.0.1:8080"),
        help="the gateway (default: HYPEREYES_URL, else http://127.0.0.1:8080)",
    )
    ask_parser.add_argument(
        "--key", help="API key (default: HYPEREYES_API_KEY, else the key `hypereyes up` made)"
    )
    ask_parser.add_argument(
        "--session",
        help="a follow-up in this session (its id ends the answer's last line): the earlier "
        "questions, answers and images are its context",
    )
    ask_parser.add_argument(
        "--json", action="store_true", help="print only the answer object, as JSON (scripts)"
    )
    evaluate.add_parser(commands)
    args = parser.parse_args(argv)
    if args.command == "up":
        ports = Ports(
            args.search_port,
            args.search_public_port,
            args.policy_port,
            args.worker_port,
            args.gateway_port,
        )
        up(args.host, ports, workers=args.workers, gateway_workers=args.gateway_workers)
        return
    if args.command == "eval":
        evaluate.main(args)
        return
    try:
        ask(
            args.url,
            api_key(args.key),
            args.image,
            args.question,
            session=args.session,
            as_json=args.json,
        )
    except AskError as exc:
        sys.exit(f"hypereyes ask: {exc}")


if __name__ == "__main__":
    main()
