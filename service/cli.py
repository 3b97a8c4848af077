"""The ``stillpoint`` console script.

Each subcommand lives in its own module, which exposes
``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int``. Modules are imported only when their
subcommand runs, so ``stillpoint stabilize`` never imports zenoh or FastAPI.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "stabilize": ("service.offline", "stabilize a video file offline and write a report"),
    "serve": ("service.runtime.serve", "run the streaming service (zenoh + REST API)"),
    "demo": ("service.runtime.demo", "run service + synthetic publisher, embedded zenoh"),
    "worker": ("service.cluster.worker", "run feed engines as a cluster worker (zenoh)"),
    "evaluate": ("service.evaluation.cli", "score Stillpoint against peer stabilizers"),
    "keygen": ("service.runtime.keygen", "generate an API key, or every deployment secret"),
}


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stillpoint", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        # Only the chosen subcommand's module is imported (its dependencies may be heavy).
        if name in argv:
            importlib.import_module(module_name).add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(args_list).parse_args(args_list)
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.run(args))


if __name__ == "__main__":
    sys.exit(main())
