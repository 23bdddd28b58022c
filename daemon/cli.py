"""``sonotrackd``: the command line. Each subcommand lives in its own module.

A module named here provides ``configure(parser)`` and ``run(args) -> int``; only the chosen
command's module is imported (``sonotrackd --help`` imports none: it answers at once). Typed
errors (``SonotrackError``) become one line on stderr and exit status 2, a configuration error
(``ConfigError``) of ``run`` or ``check-config`` exit status 78 (EX_CONFIG, which the unit
does not restart on); no traceback reaches a user.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys

from daemon import __version__
from daemon.errors import ConfigError, SonotrackError

#: sysexits.h EX_CONFIG: the configuration is wrong; restarting will not help
EX_CONFIG = 78
#: the commands whose ConfigError is exit status EX_CONFIG
CONFIG_COMMANDS = frozenset({"run", "check-config"})
DESCRIPTION = """\
Track a dark target (cyst, vessel) in ultrasound video and publish its position, size and
angle to a robot or PLC over Modbus, a serial line, a status page and a feature log."""
EPILOG = """\
configuration: --config FILE, else $SONOTRACK_CONFIG, else /etc/sonotrack/sonotrack.toml,
else the built-in defaults (the daemon says which it uses).

examples:
  sonotrackd run --config /etc/sonotrack/sonotrack.toml   start tracking
  sonotrackd check-config my.toml                         check a configuration
  sonotrackd COMMAND --help                               the options of one command

exit status: 0 done, 2 bad input, 78 configuration error, 130 interrupted."""

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("daemon.run", "run the real-time tracking daemon"),
    "replay": ("daemon.replay", "track a video file, image folder or phantom sequence"),
    "compare": ("daemon.compare", "compare two runs' features (replay output or recording)"),
    "check-config": ("daemon.checkconfig", "validate a configuration, print derived parameters"),
    "devices": ("daemon.devices", "list V4L2 capture devices"),
    "registers": ("daemon.registermap", "print the Modbus register map"),
    "calibrate": ("tools.calibrate", "pixel spacing from N-wire phantom images"),
    "servo-sim": ("daemon.servosim", "closed-loop servo simulation: the law drives a probe"),
}


_ALL = object()


def build_parser(only: object = _ALL) -> argparse.ArgumentParser:
    """The parser; ``only``: the one command whose options are set up (None: none, just the
    list of commands), by default every command."""
    parser = argparse.ArgumentParser(
        prog="sonotrackd", description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"sonotrackd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if only is not _ALL and name != only:
            continue
        try:
            importlib.import_module(module).configure(p)
        except ImportError as err:  # a command whose module is missing: say so when used
            p.set_defaults(_import_error=str(err))
    return parser


def _command_in(argv: list[str]) -> str | None:
    """The command named in ``argv``: the first word that is not an option."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        parser = build_parser(_command_in(argv))  # imports that command: Ctrl-C may come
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
        # the daemon's configuration is wrong (the unit must not restart); for the tools a
        # ConfigError mostly names their own command-line input: bad input, 2
        config_cmd = args.command in CONFIG_COMMANDS
        return EX_CONFIG if isinstance(err, ConfigError) and config_cmd else 2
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
