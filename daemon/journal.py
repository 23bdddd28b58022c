"""The recording's journal: what the loop did between frames, in order, for a replay.

A replay gives the live run's numbers only when it does what the loop did at the same frames:
the commands applied (a release, a pause, an ellipse), each acquisition job submitted and the
tick at which its result was taken (the worker runs beside the loop), and on each frame
whether the tracker ran and whether lost targets were re-acquired in the loop. The loop, the
control and the acquisition worker tell the journal; the journal hands every note to the
running recording (an output with ``record_event``), which writes them with the frame they
applied to (``daemon.drivers.recorder``); ``daemon.playback`` replays them.

Nothing is noted while no recording runs (a note costs one attribute look-up then).

A recording started while targets are tracked (the page's button, the StartRecording
command) begins with a ``state`` note: the tracker's state, the pause and profile, and the
acquisition jobs under way, pickled (``snapshot``); the replay restores it with an unpickler
that admits only the tracker's own classes and numpy arrays (``daemon.playback``).
"""

from __future__ import annotations

import dataclasses
import json
import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from daemon import commands as cmd
from daemon.errors import SourceError


def command_fields(c: cmd.Command) -> dict[str, Any]:
    """A command as plain data: ``{"type": class name, "args": fields}``."""
    return {"type": type(c).__name__, "args": dataclasses.asdict(c)}


def command_from(fields: dict[str, Any]) -> cmd.Command:
    """The command ``command_fields`` wrote (ValueError for one this version does not know)."""
    cls = getattr(cmd, str(fields.get("type", "")), None)
    if cls is None or not dataclasses.is_dataclass(cls):
        raise ValueError(f"unknown command {fields.get('type')!r}")
    args = dict(fields.get("args") or {})
    if cls is cmd.SetDesired:
        args["values"] = tuple(tuple(v) for v in args.get("values", ()))
    return cls(**args)


class Journal:
    """Hands notes to the recording output of ``control`` (``control.recorder``), if any."""

    def __init__(self, control: Any) -> None:
        self.control = control

    @property
    def active(self) -> bool:
        return getattr(self.control.recorder, "record_event", None) is not None

    def note(self, event: str, fields: dict[str, Any]) -> None:
        """Tell the running recording ``event`` (never raises, never blocks)."""
        hook = getattr(self.control.recorder, "record_event", None)
        if hook is not None:
            hook(event, fields)

    def command(self, c: cmd.Command) -> None:
        """A command the loop has just applied (a recording just started: its state)."""
        if isinstance(c, cmd.StartRecording) and self.active:
            self.note("state", {"blob": snapshot(self.control)})
        elif self.active:
            self.note("command", command_fields(c))

    def tick(self, tracked: bool, deferred: bool) -> None:
        """This frame's tracker step: run or not (``tracked``), lost targets re-acquired by
        the worker (``deferred``) or in the step."""
        if self.active:
            self.note("tick", {"tracked": tracked, "deferred": deferred})


def snapshot(control: Any) -> bytes:
    """What the tracking holds now, for a replay of a recording that starts here."""
    pipeline = control.pipeline
    tracker = getattr(pipeline, "tracker", None)
    acq = control.acquisitions
    jobs = [(p.job_id, p.what, p.job) for p in getattr(acq, "_pending", [])]
    state = {
        "targets": getattr(tracker, "_targets", {}),
        "roi": getattr(tracker, "_roi", None),
        "reacquire_wanted": set(getattr(tracker, "reacquire_wanted", ())),
        "image_origin": getattr(pipeline, "_image_origin", (0.0, 0.0)),
        "profile": getattr(pipeline, "profile", None),
        "paused": bool(control.paused),
        "jobs": jobs,
    }
    return pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)


def json_lines(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """(line number, record) for each JSON line of a ``.jsonl`` file (a recording's index, a
    replay's output), blank lines skipped; a file that cannot be read or a line that is not
    JSON is a SourceError naming the file (and the line)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise SourceError(f"{path}: cannot read: {err.strerror}") from None
    for n, raw in enumerate(text.splitlines(), 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
        except ValueError:
            raise SourceError(f"{path}:{n}: not a JSON line") from None
        yield n, record
