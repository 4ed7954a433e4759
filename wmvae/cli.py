"""The ``wmvae`` console script.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; a module is imported only when its subcommand runs, so
``wmvae train`` never loads the server and ``wmvae --help`` loads nothing.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util  # find_spec; `import importlib` alone does not load it
import logging
import os
import sys

# name -> (module, one-line help). The order is the order of the main job.
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("sim_runner.collect", "collect a data set of random pushes in a PyBullet scene (HDF5)"),
    "augment": ("sim_runner.augment", "more episodes from the scene's symmetries (mirror 2 x, dihedral 8 x), re-rendered (granular, cloth)"),
    "data": ("wmvae.data.cli", "inspect and validate a collected data set"),
    "train": ("wmvae.training.cli", "train the world model, the novelty VAE and the decoder"),
    "eval": ("wmvae.evaluation.cli", "the world model's health check on held-out episodes: skill per horizon, action ranks"),
    "serve": ("server.cli", "serve /plan, /rollout and /novelty over HTTP and gRPC"),
    "bench": ("sim_runner.bench", "run MPC episodes against a server for every (scene, w): the paper's tables"),
    "report": ("sim_runner.report_page", "one offline HTML page of a benchmark: tables, paired statistics, plots, episodes, models"),
    "demo": ("sim_runner.demo", "the main job end to end, offline: collect, train, serve, benchmark"),
    "quickstart": ("sim_runner.quickstart", "build an untrained world model, encode an image, roll out random actions"),
}


def _available() -> dict[str, tuple[str, str]]:
    return {name: entry for name, entry in COMMANDS.items() if importlib.util.find_spec(entry[0]) is not None}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<11} {help_}" for name, (_, help_) in _available().items())
    return argparse.ArgumentParser(
        prog="wmvae",
        description="WM-VAE: planning with a DINO-WM world model and a VAE novelty detector.",
        epilog=f"commands:\n{lines}\n\n'wmvae COMMAND --help' shows a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=os.environ.get("WMVAE_LOG", "INFO"), format="%(levelname)s %(name)s: %(message)s")
    commands = _available()
    top = _top_parser()
    top.add_argument("command", nargs="?", help=argparse.SUPPRESS)
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0
    if argv[0] not in commands:
        top.error(f"unknown command {argv[0]!r}; choose from {', '.join(commands)}")
    name = argv[0]
    module = importlib.import_module(commands[name][0])
    parser = argparse.ArgumentParser(prog=f"wmvae {name}", description=commands[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"wmvae {name}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, PermissionError, RuntimeError) as exc:
        if os.environ.get("WMVAE_DEBUG"):
            raise
        print(f"wmvae {name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
