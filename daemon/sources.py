"""The one frame-source factory, for ``run``, ``replay``, ``calibrate`` and ``check-config``.

The source is the registry's driver of ``source.kind``, built from ``[source.<kind>]``. A
command that reads as fast as it can (replay, calibrate) asks for an unpaced source; replay
also asks for a finite one and names its input on the command line (``with_input``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from daemon import registry
from daemon.errors import ConfigError, UsageError
from daemon.frames import FrameSource

if TYPE_CHECKING:
    from daemon.config import SettingsBase as Settings

#: capture read timeout: bounds how long stopping the capture thread can take
CAPTURE_READ_TIMEOUT_S = 0.1
#: set to 1 by the installed systemd unit (``Environment=``): the daemon then runs on a
#: simulated source only with ``source.allow_simulated = true``
INSTALLED_ENV = "SONOTRACK_INSTALLED"


def installed() -> bool:
    """Whether this process is the installed service (the unit sets SONOTRACK_INSTALLED=1)."""
    return os.environ.get(INSTALLED_ENV, "") == "1"


def simulated(settings: Settings) -> bool:
    """Whether the configured source's driver declares its frames simulated (the phantom)."""
    driver = registry.source_drivers().get(settings.source.kind)
    return driver is not None and driver.simulated


def build_source(
    settings: Settings,
    origin: str | Path | None = None,
    *,
    paced: bool = True,
    finite: bool = False,
) -> tuple[FrameSource, dict[str, Any]]:
    """The configured frame source (not opened) and the capture-thread options that suit it.

    A source the configuration names wrongly (unknown phantom sequence, missing video file)
    is a ConfigError naming ``origin`` (the configuration file), the key and the value."""
    kind = settings.source.kind
    try:
        driver = registry.source_driver(kind)
    except KeyError:
        raise ConfigError(f"{origin or '<config>'}: source.kind = {kind!r}: no such frame "
                          f"source (have {', '.join(registry.source_drivers())})") from None
    if driver.simulated and paced and installed() and not settings.source.allow_simulated:
        raise ConfigError(
            f"{origin or '<config>'}: source.kind = {kind!r} is a simulator, not a scanner: "
            f"the installed service ({INSTALLED_ENV}=1) runs on it only with "
            "[source] allow_simulated = true")
    request = registry.SourceRequest(
        fps=settings.loop.fps, paced=paced, finite=finite,
        origin=str(origin) if origin is not None else "",
    )
    source, opts = driver.build(settings.source.selected(), request)
    return source, {"read_timeout_s": CAPTURE_READ_TIMEOUT_S, **opts}


def with_input(settings: Settings, spec: str) -> Settings:
    """``settings`` with the source a command line names: ``KIND:VALUE`` (a registered kind
    with a ``replay_key``: phantom:tilt) or a path (the kind that ``takes_paths``)."""
    drivers = registry.source_drivers()
    kind, sep, value = spec.partition(":")
    driver = drivers.get(kind) if sep else None
    if driver is None or driver.replay_key is None:
        driver = next((d for d in drivers.values() if d.takes_paths and d.replay_key), None)
        if driver is None:
            raise UsageError(f"{spec}: no frame source reads files here")
        value = spec
    assert driver.replay_key is not None
    current = getattr(settings.source, driver.kind)
    try:
        cfg = driver.config_model.model_validate(
            {**current.model_dump(), driver.replay_key: value}
        )
    except ValidationError as err:
        first = err.errors()[0]["msg"].removeprefix("Value error, ")
        raise UsageError(f"{spec}: {first}") from None
    source = settings.source.model_copy(update={"kind": driver.kind, driver.kind: cfg})
    return settings.model_copy(update={"source": source})


def describe_source(settings: Settings) -> str:
    """One line about the configured source (check-config)."""
    kind = settings.source.kind
    driver = registry.source_drivers().get(kind)
    if driver is None or driver.describe is None:
        return kind
    return driver.describe(settings.source.selected())
