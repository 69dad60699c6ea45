"""The ``orion`` command: one thin subcommand per pipeline stage.

Each stage keeps its subcommands in ``orion_jax/<stage>/commands.py`` with a
``register(subparsers)`` function; this module only collects them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from orion_jax import jitcache
from orion_jax.config import ConfigError

_COMMAND_MODULES = (
    "orion_jax.objectives.commands",
    "orion_jax.nn.commands",
    "orion_jax.arena.commands",
    "orion_jax.data.commands",
    "orion_jax.train.commands",
    "orion_jax.evaluate.commands",
    "orion_jax.viz.commands",
    "orion_jax.pipeline",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every stage's subcommands."""
    parser = argparse.ArgumentParser(
        prog="orion", description=__doc__.splitlines()[0].replace("``", "")
    )
    parser.add_argument(
        "--compile-cache",
        metavar="DIR",
        default=None,
        help="folder of JAX's persistent compilation cache, or 'off' (default: "
        "$ORION_JAX_COMPILE_CACHE, else ~/.cache/orion-jax/xla; see orion_jax.jitcache)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:  # the stage has no commands yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``orion`` console script."""
    args = build_parser().parse_args(argv)
    try:
        jitcache.enable(args.compile_cache)
        result = args.func(args)
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"orion {args.command}: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # a run stopped on purpose (train.divergence.TrainingDiverged)
        if not hasattr(err, "cli_exit"):
            raise
        print(f"orion {args.command}: {err.cli_says}: {err}", file=sys.stderr)
        return int(err.cli_exit)
    except ModuleNotFoundError as err:
        if (err.name or "").startswith("orion_jax"):  # a bug of ours: keep the traceback
            raise
        print(
            f"orion {args.command}: error: this needs the Python package {err.name!r}, which "
            "is not installed (pip install -e . installs every dependency)",
            file=sys.stderr,
        )
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
