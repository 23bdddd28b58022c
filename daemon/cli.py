"""``sonotrackd``: the command line. Each subcommand lives in its own module.

A module named here provides ``configure(parser)`` and ``run(args) -> int``. Typed errors
(``SonotrackError``) become one line on stderr and exit status 2; no traceback reaches a user.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys

from daemon import __version__
from daemon.errors import SonotrackError

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("daemon.run", "run the real-time tracking daemon"),
    "replay": ("daemon.replay", "track a video file, image folder or phantom sequence"),
    "compare": ("daemon.compare", "compare two runs' features (replay output or recording)"),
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
    try:
        parser = build_parser()  # imports every command's module: Ctrl-C may come meanwhile
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        return 130
    if getattr(args, "_import_error", None):
        print(f"sonotrackd {args.command}: not available: {args._import_error}", file=sys.stderr)
        return 2
    try:
        code = int(importlib.import_module(args._module).run(args) or 0)
        sys.stdout.flush()  # a full disk or a closed pipe shows here, not at interpreter exit
        return code
    except SonotrackError as err:
        logging.getLogger("sonotrack").debug("error", exc_info=True)
        print(f"sonotrackd {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        _drop_stdout()
        return 0
    except OSError as err:
        # a write that failed for want of room or of the device (stdout on a full disk, a
        # vanished terminal): the command's result could not be delivered
        if err.filename is not None or err.errno not in _WRITE_FAILURES:
            raise
        _drop_stdout()
        print(f"sonotrackd {args.command}: error: cannot write the output: "
              f"{err.strerror or err}", file=sys.stderr)
        return 2


_WRITE_FAILURES = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO})


def _drop_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass
