"""The built-in phantom: a B-mode simulator with ground truth, a frame source of its own.

- ``sequences``: the simulator (speckle, depth gain, the grabber's blur, overlays) and the six
  sequences of the thesis's test routine;
- ``cases``: the hard cases (motion 2-20 px a frame in four directions, touching and
  overlapping neighbours, bright structures, contrast, size, scanner layouts).

Every public name of ``sequences`` is importable from here (``from daemon.drivers.phantom
import render``); this module adds the driver declaration.
"""

from __future__ import annotations

from typing import Any

from daemon.config import Section as _Section
from daemon.drivers.phantom import sequences as _sequences
from daemon.drivers.phantom.sequences import PhantomSource
from daemon.errors import SourceError
from daemon.registry import SourceDriver, SourceRequest


def __getattr__(name: str) -> Any:
    """The simulator's names (``render``, ``SEQUENCES``, ``HARD_CASES``, ...)."""
    try:
        return getattr(_sequences, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


class PhantomSourceConfig(_Section):
    """``[source.phantom]``: the built-in simulator (no hardware)."""

    sequence: str = "lateral"
    seed: int = 1
    loop: bool = True
    realtime: bool = True


def _build_source(cfg: PhantomSourceConfig, req: SourceRequest) -> tuple[PhantomSource, dict]:
    from daemon.errors import ConfigError

    realtime = cfg.realtime and req.paced
    try:
        source = PhantomSource(
            cfg.sequence, seed=cfg.seed, loop=cfg.loop and not req.finite, realtime=realtime,
            fps=req.fps,
        )
    except SourceError as err:
        raise ConfigError(f"{req.where()}source.phantom.sequence = {cfg.sequence!r}: {err}") \
            from None
    return source, {"lossless": not realtime}


def _describe(cfg: PhantomSourceConfig) -> str:
    return f"phantom {cfg.sequence!r} (seed {cfg.seed})"


#: simulated: every vector says SIMULATED, and the installed service needs
#: ``source.allow_simulated = true`` to run on it
DRIVER = SourceDriver("phantom", PhantomSourceConfig, _build_source, replay_key="sequence",
                      describe=_describe, simulated=True)
