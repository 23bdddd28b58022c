"""The built-in phantom: a B-mode simulator with ground truth, a frame source of its own.

- ``sequences``: the simulator (speckle, depth gain, the grabber's blur, overlays) and the six
  sequences of the thesis's test routine;
- ``cases``: the hard cases (motion 2-20 px a frame in four directions, touching and
  overlapping neighbours, bright structures, contrast, size, scanner layouts).
- ``closedloop``: ``scene = "servo"``, servo-sim's scene seen from a probe moved by the
  daemon's own published servo command (a closed loop inside ``sonotrackd run``).

Every public name of ``sequences`` is importable from here (``from daemon.drivers.phantom
import render``); this module adds the driver declaration.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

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
    scene: Literal["sequence", "servo"] = Field(
        "sequence", description="play `sequence`, or \"servo\": a probe moved by the "
        "daemon's own servo command (closed loop; docs/servo.md)")
    start_dx_mm: float = Field(10.0, ge=-13, le=13, description="servo scene: start offset of cx")
    start_dy_mm: float = Field(-8.0, ge=-13, le=13, description="servo scene: of cy")
    start_dtheta_deg: float = Field(20.0, ge=-30, le=30, description="servo scene: of theta")
    robot_lag_frames: int = Field(2, ge=0, le=3, description="servo scene: the robot's lag")
    robot_noise_mm_s: float = Field(0.1, ge=0, le=10, description="servo scene: velocity noise")
    robot_noise_deg_s: float = Field(0.1, ge=0, le=10, description="servo scene: turn noise")


def _build_source(cfg: PhantomSourceConfig, req: SourceRequest) -> tuple[Any, dict]:
    from daemon.errors import ConfigError

    realtime = cfg.realtime and req.paced
    if cfg.scene == "servo" and not req.finite:  # replay plays the sequence it names
        return _build_closed_loop(cfg, req, realtime)
    try:
        source = PhantomSource(
            cfg.sequence, seed=cfg.seed, loop=cfg.loop and not req.finite, realtime=realtime,
            fps=req.fps,
        )
    except SourceError as err:
        raise ConfigError(f"{req.where()}source.phantom.sequence = {cfg.sequence!r}: {err}") \
            from None
    return source, {"lossless": not realtime}


def _build_closed_loop(cfg: PhantomSourceConfig, req: SourceRequest, realtime: bool
                       ) -> tuple[Any, dict]:
    from daemon.drivers.phantom.closedloop import ClosedLoopSource

    source = ClosedLoopSource(
        (cfg.start_dx_mm, cfg.start_dy_mm, cfg.start_dtheta_deg), cfg.robot_lag_frames,
        cfg.robot_noise_mm_s, cfg.robot_noise_deg_s, seed=cfg.seed, realtime=realtime,
        fps=req.fps)
    return source, {"lossless": not realtime}


def _describe(cfg: PhantomSourceConfig) -> str:
    if cfg.scene == "servo":
        return (f"phantom closed-loop servo scene (start {cfg.start_dx_mm:g} mm, "
                f"{cfg.start_dy_mm:g} mm, {cfg.start_dtheta_deg:g} deg; seed {cfg.seed})")
    return f"phantom {cfg.sequence!r} (seed {cfg.seed})"


#: simulated: every vector says SIMULATED, and the installed service needs
#: ``source.allow_simulated = true`` to run on it
DRIVER = SourceDriver("phantom", PhantomSourceConfig, _build_source, replay_key="sequence",
                      describe=_describe, simulated=True)
