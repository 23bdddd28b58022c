"""The command handshake, as pure functions: what ``cmd_echo_id`` .. ``cmd_reason`` say.

A PLC writes a command (``cmd_code``, with its arguments and a ``cmd_id`` of its choosing);
the server echoes the id at once with EXECUTING (the previous command's state and reason are
cleared), and the daemon's report turns it into DONE, or FAILED with a reason
(``daemon.commands.Failure``). A report is matched by the server's ``ticket`` (its number for
the submission), so a late report of an earlier command changes nothing. NONE (code 0) has no
effect and is DONE at once: a PLC may write it to see the handshake answer.

The server keeps one ``Handshake``: ``start`` on every accepted write of ``cmd_code``,
``finish`` on every report (``started`` and ``finished`` on its ``CommandStatus``), and writes
``registers()`` at ``ADDRESS`` (they are also in every frame's block, through
``Context.handshake``).
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.commands import Failure, Outcome
from daemon.registers.table import HANDSHAKE_BASE, CommandState

#: the first register of the handshake (cmd_echo_id, cmd_echo_code, cmd_state, cmd_reason)
ADDRESS = HANDSHAKE_BASE


@dataclass(frozen=True, slots=True)
class CommandStatus:
    """The handshake's state: the command shown (id and code), where it is, why it failed."""

    cmd_id: int = 0
    code: int = 0
    state: CommandState = CommandState.IDLE
    reason: int = Failure.NONE
    ticket: int | None = None  #: the submission whose report is awaited (EXECUTING only)

    def registers(self) -> tuple[int, int, int, int]:
        """cmd_echo_id, cmd_echo_code, cmd_state, cmd_reason."""
        return (self.cmd_id & 0xFFFF, self.code & 0xFFFF, int(self.state),
                int(self.reason) & 0xFFFF)


def started(cmd_id: int | None, code: int, ticket: int | None) -> CommandStatus:
    """A command was accepted and submitted as ``ticket`` (None: nothing was submitted, as for
    NONE, so it is DONE at once). ``cmd_id`` None (a command without an id, e.g. a coil): 0."""
    cid = 0 if cmd_id is None else int(cmd_id)
    if ticket is None:
        return CommandStatus(cid, code, CommandState.DONE)
    return CommandStatus(cid, code, CommandState.EXECUTING, Failure.NONE, ticket)


def finished(status: CommandStatus, ticket: int, outcome: Outcome) -> CommandStatus:
    """The daemon's report for ``ticket``: DONE, or FAILED with the outcome's reason; a report
    for another ticket than the one awaited (an earlier command's) changes nothing."""
    if status.state != CommandState.EXECUTING or status.ticket != ticket:
        return status
    if outcome.ok:
        return CommandStatus(status.cmd_id, status.code, CommandState.DONE)
    reason = outcome.reason if outcome.reason != Failure.NONE else Failure.ERROR
    return CommandStatus(status.cmd_id, status.code, CommandState.FAILED, reason)


#: reports kept that came before their command's start (the daemon can carry a command out
#: and report it before the server has handled the queue's answer); older ones are dropped
EARLY_REPORTS = 16


class Handshake:
    """The server's handshake: its ``status`` and reports that came before their start."""

    def __init__(self) -> None:
        self.status = CommandStatus()
        self._early: dict[int, Outcome] = {}

    def registers(self) -> tuple[int, int, int, int]:
        return self.status.registers()

    def start(self, cmd_id: int | None, code: int, ticket: int | None) -> None:
        """An accepted write of ``cmd_code`` (``ticket``: its submission, None if none)."""
        self.status = started(cmd_id, code, ticket)
        if ticket is not None and ticket in self._early:
            self.status = finished(self.status, ticket, self._early.pop(ticket))

    def finish(self, ticket: int, outcome: Outcome) -> bool:
        """The daemon's report for ``ticket``; True when the registers change."""
        new = finished(self.status, ticket, outcome)
        if new is not self.status:
            self.status = new
            return True
        if self.status.ticket is None or ticket > self.status.ticket:
            self._early[ticket] = outcome  # its start is still to come (or it has none)
            while len(self._early) > EARLY_REPORTS:
                del self._early[min(self._early)]
        return False
