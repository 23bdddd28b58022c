"""The service's parts stay small: no class over 250 lines, no function over 60 lines."""

from __future__ import annotations

from pathlib import Path

from tools.code_shape import MAX_CLASS_LINES, MAX_FUNCTION_LINES, over_limits, spans

DAEMON = Path(__file__).resolve().parents[1] / "daemon"
#: the service and the parts it was split into, and the wiring they use
SERVICE_PARTS = ("service.py", "loop.py", "control.py", "feed.py", "status.py",
                 "autoacquire.py", "run.py", "outputs.py", "registry.py", "sources.py",
                 "config.py")


def test_the_service_parts_are_within_the_limits() -> None:
    paths = [DAEMON / name for name in SERVICE_PARTS]
    assert over_limits(paths) == []


def test_the_counter_sees_a_long_function(tmp_path: Path) -> None:
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    src = tmp_path / "long.py"
    src.write_text(f"class A:\n    def f(self):\n{body.replace('    ', '        ')}\n"
                   f"def g():\n    return 1\n")
    got = {name: n for _, name, n in spans(src)}
    assert got["A.f"] == MAX_FUNCTION_LINES + 1 and got["g"] == 2
    assert [line.split(": ")[1] for line in over_limits([src])] == ["function A.f"]
    assert MAX_CLASS_LINES == 250
