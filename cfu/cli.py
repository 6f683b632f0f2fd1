"""The ``cfu`` command: the method's jobs, one subcommand each.

Subcommands register lazily so that ``cfu --help`` and jobs without torch stay fast and light.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# name -> (module, one-line help). Each module defines ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "envs": ("cfu.envs_cli", "generate BARN-style or polygon environments with PNG previews"),
    "supervise": ("cfu.supervision.job", "compute CFU / C-Uniform supervision for local scenes"),
    "dataset": ("cfu.dataset", "build the local-perception data set (scenes + supervision)"),
    "train": ("cfu.train", "train the CFU sampler"),
    "calibrate": ("cfu.calibrate", "choose and fold in the sampling temperature of a trained sampler"),
    "eval": ("cfu.evaluation.cli", "run the paper's experiments and write tables and figures"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cfu", description="C-Free-Uniform: supervision, data, training, evaluation.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        # Arguments are added on demand (see main) so that importing every job is not needed for --help.
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # Find the subcommand, then let its module add its arguments before the full parse.
    name = next((a for a in argv if not a.startswith("-")), None)
    if name in SUBCOMMANDS:
        module = importlib.import_module(SUBCOMMANDS[name][0])
        sub_action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        module.add_arguments(sub_action.choices[name])
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    from .configuration import ConfigError
    from .errors import UserError
    from .map_files import MapFormatError

    try:
        return int(module.run(args) or 0)
    except (UserError, ConfigError, MapFormatError, FileNotFoundError) as exc:
        print(f"cfu {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
