"""The CPU each service spends importing before it can serve, and `hypereyes --help`:
every test stack, `hypereyes up` and every pod start pays it (issue 33: ≤ 1 s each).

    .venv/bin/python cli/bench/bench_imports.py [--runs 3]

Each is imported in a fresh interpreter, as a start does (its `__main__` module, which
imports the app); the least CPU of `--runs` is printed, user and system together, beside
an interpreter that imports nothing (the floor). Where bytecode was not compiled at
install (`make env` does), each start compiles every module it imports: the figures say
so by being two to three times higher.
"""

import argparse
import resource
import subprocess
import sys

STARTS = {
    "python (nothing)": ["-c", "pass"],
    "gateway": ["-c", "import hypereyes_gateway.__main__"],
    "orchestrator": ["-c", "import hypereyes_orchestrator.__main__"],
    "search adapter": ["-c", "import hypereyes_search.__main__"],
    "policy-sim": ["-c", "import hypereyes_policy_sim.__main__"],
    "hypereyes --help": ["-m", "hypereyes_cli", "--help"],
}


def cpu_s(argv: list[str]) -> float:
    """The CPU seconds of one interpreter running `argv`."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, *argv], check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(runs: int) -> None:
    for name, argv in STARTS.items():
        least = min(cpu_s(argv) for _ in range(runs))
        print(f"{name:<18} {least:5.2f} s CPU")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="starts of each; the least counts")
    main(parser.parse_args().runs)
