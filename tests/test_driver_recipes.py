"""The recipes of docs/architecture.md, followed by a test: add a source, add an output.

A source or an output is one driver (a config model, a ``build`` and a ``DRIVER``
declaration); here each is registered from the test instead of living in daemon/drivers/,
and nothing else in the daemon changes to use it.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from pydantic import Field

from daemon import registry
from daemon.cli import main
from daemon.commands import CommandQueue
from daemon.config import Section, settings_from_dict
from daemon.errors import ConfigError, DriverError
from daemon.features import FeatureVector
from daemon.frames import Frame
from daemon.outputs import OutputBase
from daemon.service import Service


# --------------------------------------------------------------------------- a source
class DiscConfig(Section):
    """``[source.disc]``: a dark disc drifting right over a bright speckled background."""

    motion: Literal["still", "drift"] = "drift"
    frames: int = Field(12, ge=1)
    radius_px: float = Field(24.0, gt=4)
    step_px: float = 2.0


def disc_centre(cfg: DiscConfig, index: int) -> tuple[float, float]:
    dx = cfg.step_px * index if cfg.motion == "drift" else 0.0
    return 120.0 + dx, 110.0


class DiscSource:
    """A finite FrameSource of ``cfg.frames`` frames with the disc's centre as truth."""

    def __init__(self, cfg: DiscConfig) -> None:
        self.cfg = cfg
        self.name = f"disc:{cfg.motion}"
        self._i = 0
        self._rng = np.random.default_rng(7)

    def open(self) -> None:
        self._i = 0

    def read(self, timeout_s: float) -> Frame | None:
        if self._i >= self.cfg.frames:
            raise EOFError
        h, w = 220, 300
        yy, xx = np.mgrid[0:h, 0:w]
        cx, cy = disc_centre(self.cfg, self._i)
        image = 170.0 + self._rng.normal(0.0, 12.0, (h, w))
        image[(xx - cx) ** 2 + (yy - cy) ** 2 <= self.cfg.radius_px**2] = 35.0
        frame = Frame(np.clip(image, 0, 255).astype(np.uint8), self._i, time.monotonic(),
                      truth=(cx, cy))
        self._i += 1
        return frame

    def close(self) -> None:
        pass


def build_disc(cfg: DiscConfig, req: registry.SourceRequest) -> tuple[DiscSource, dict]:
    return DiscSource(cfg), {"lossless": True}


DISC = registry.SourceDriver("disc", DiscConfig, build_disc, replay_key="motion",
                             describe=lambda c: f"disc {c.motion}")


@pytest.fixture
def disc_source():
    registry.register(DISC)
    yield DISC
    registry.unregister(DISC)


def test_a_registered_source_is_configured_and_replayed(disc_source, tmp_path: Path,
                                                       capsys) -> None:
    # its table validates like any other, unknown keys named with their path
    s = settings_from_dict({"source": {"kind": "disc", "disc": {"frames": 5}}}, "t.toml")
    assert s.source.disc.frames == 5 and s.source.phantom.sequence == "lateral"
    with pytest.raises(ConfigError, match=r"t\.toml: source\.disc\.speed: unknown key"):
        settings_from_dict({"source": {"disc": {"speed": 3}}}, "t.toml")
    # replay disc:drift runs it through the one source factory, finite and unpaced
    cfg = tmp_path / "c.toml"
    cfg.write_text("[source.disc]\nframes = 8\n")
    out = tmp_path / "out.jsonl"
    x0, y0 = disc_centre(DiscConfig(), 0)
    assert main(["replay", "disc:drift", "--config", str(cfg), "--seed", f"{x0:g},{y0:g}",
                 "--out", str(out)]) == 0
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["frame"] for r in recs] == list(range(8))  # every frame, then the source ended
    tracked = [r for r in recs if r["valid"]]
    assert len(tracked) >= 6, recs
    for r in tracked:
        cx, cy = disc_centre(DiscConfig(), r["frame"])
        assert math.hypot(r["cx_px"] - cx, r["cy_px"] - cy) < 2.0, r
        assert r["area_px"] == pytest.approx(math.pi * 24.0**2, rel=0.1)
    # check-config describes it through the driver
    (tmp_path / "k.toml").write_text('[source]\nkind = "disc"\n')
    assert main(["check-config", str(tmp_path / "k.toml")]) == 0
    assert "source: disc drift" in capsys.readouterr().out


def test_without_the_driver_its_kind_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"source\.kind = 'disc'"):
        settings_from_dict({"source": {"kind": "disc"}}, "t.toml")


# --------------------------------------------------------------------------- an output
class ProbeConfig(Section):
    """``[probe]``: an output that keeps what it receives."""

    enabled: bool = False
    label: str = "one"


class ProbeOutput(OutputBase):
    instances: list[ProbeOutput] = []

    def __init__(self, cfg: ProbeConfig) -> None:
        self.name = f"probe-{cfg.label}"
        self.cfg = cfg
        self.vectors: list[FeatureVector] = []
        self.frames: list[int] = []
        self.events: list[str] = []
        self.started = self.stopped = False
        ProbeOutput.instances.append(self)

    def start(self, commands: CommandQueue) -> None:
        self.started = True

    def publish(self, fv: FeatureVector) -> None:
        self.vectors.append(fv)

    def publish_frame(self, frame: Frame, fv: FeatureVector) -> None:
        self.frames.append(frame.seq)

    def event(self, name: str, fields: dict) -> None:
        self.events.append(name)

    def stop(self) -> None:
        self.stopped = True


def build_probe(cfg: ProbeConfig, ctx: registry.OutputContext) -> ProbeOutput | None:
    return ProbeOutput(cfg) if cfg.enabled else None


PROBE = registry.OutputDriver("probe", ProbeConfig, build_probe, order=40)


@pytest.fixture
def probe_output():
    ProbeOutput.instances = []
    registry.register(PROBE)
    yield PROBE
    registry.unregister(PROBE)


QUIET = ('[source.phantom]\nrealtime = false\n[feature_log]\nenabled = false\n'
         '[modbus.tcp]\nenabled = false\n[http]\nenabled = false\n')


def test_a_registered_output_receives_vectors_and_restarts_alone(probe_output,
                                                                 tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(QUIET + '[probe]\nenabled = true\n')
    from daemon.config import load_settings

    svc = Service(load_settings(cfg), config_path=cfg)
    (probe,) = ProbeOutput.instances
    svc.start()
    try:
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and len(probe.frames) < 10:
            svc.tick()
        assert probe.started and probe.events == ["start"]
        assert len(probe.frames) >= 10, "the probe got no frames"
        beats = [fv.heartbeat for fv in probe.vectors]
        assert beats == sorted(beats) and len(set(beats)) == len(beats)
        assert any(fv.valid for fv in probe.vectors)
        # a reload that changes only [probe] restarts only the probe
        cfg.write_text(QUIET + '[probe]\nenabled = true\nlabel = "two"\n')
        assert svc.reload() is True
        old, new = ProbeOutput.instances
        assert old is probe and old.stopped and new.started and new.name == "probe-two"
        assert old.events == ["start"] and new.events == ["reload"]
        n_old, n = len(old.vectors), len(new.vectors)
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and len(new.vectors) < n + 3:
            svc.tick()
        assert len(new.vectors) >= n + 3 and len(old.vectors) == n_old
        # a reload that changes another section leaves the probe running as it is
        cfg.write_text(QUIET + '[probe]\nenabled = true\nlabel = "two"\n'
                       '[serial]\nbaudrate = 9600\n')
        assert svc.reload() is True
        assert len(ProbeOutput.instances) == 2 and not new.stopped
    finally:
        svc.close()
    assert new.stopped and new.events[-1] == "stop"


# --------------------------------------------------------------------------- a broken driver
def test_a_driver_that_cannot_load_is_one_clear_line(tmp_path: Path, monkeypatch,
                                                    capsys) -> None:
    pkg = tmp_path / "fakedrivers"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("X = 1\n")  # no DRIVER: not a driver, just a module
    (pkg / "broken.py").write_text("import a_dependency_that_is_missing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "DRIVERS_PACKAGE", "fakedrivers")
    monkeypatch.setattr(registry, "_discovered", None)
    with pytest.raises(DriverError, match="driver broken cannot be loaded: No module named "
                                          "'a_dependency_that_is_missing'"):
        registry.drivers()
    assert main(["check-config"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["sonotrackd check-config: error: driver broken cannot be loaded: "
                   "No module named 'a_dependency_that_is_missing'"]


def test_the_checksum_follows_values_not_the_order_of_the_drivers(probe_output) -> None:
    from pydantic import create_model

    from daemon.config import SettingsBase, settings_checksum

    a = settings_from_dict({"probe": {"label": "x"}}, "t")
    b = settings_from_dict({"probe": {"label": "y"}}, "t")
    assert settings_checksum(a) != settings_checksum(b)
    # the same sections assembled in another order: the same checksum
    extra = [n for n in type(a).model_fields if n not in SettingsBase.model_fields]
    fields = {n: (type(a).model_fields[n].annotation, getattr(a, n)) for n in reversed(extra)}
    reordered = create_model("Reordered", __base__=SettingsBase, **fields)
    assert list(reordered.model_fields) != list(type(a).model_fields)
    same = reordered.model_validate(a.model_dump())
    assert settings_checksum(same) == settings_checksum(a)
