"""``sonotrackd``: the command line. Each subcommand lives in its own module.

A module named here provides ``configure(parser)`` and ``run(args) -> int``. Typed errors
(``SonotrackError``) become one line on stderr and exit status 2; no traceback reaches a user.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from daemon import __version__
from daemon.errors import SonotrackError

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("daemon.service", "run the real-time tracking daemon"),
    "replay": ("daemon.replay", "track a video file, image folder or phantom sequence"),
    "check-config": ("daemon.checkconfig", "validate a configuration, print derived parameters"),
    "devices": ("daemon.devices", "list V4L2 capture devices"),
    "registers": ("daemon.registermap", "print the Modbus register map"),
    "calibrate": ("tools.calibrate", "pixel spacing from N-wire phantom images"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sonotrackd", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"sonotrackd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).configure(p)
        except ImportError as err:  # a command whose module is missing: say so when used
            p.set_defaults(_import_error=str(err))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_import_error", None):
        print(f"sonotrackd {args.command}: not available: {args._import_error}", file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except SonotrackError as err:
        logging.getLogger("sonotrack").debug("error", exc_info=True)
        print(f"sonotrackd {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
