"""docs/architecture.md and the README's layout name every module of the tree (and no gone ones)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
ARCH = (ROOT / "docs" / "architecture.md").read_text()
README = (ROOT / "README.md").read_text()
LAYOUT = README[README.index("## Layout"):]
LAYOUT = LAYOUT[: LAYOUT.index("\n## ", 5)]


def _modules(folder: Path) -> list[str]:
    """The modules (``x.py``) and packages (``x/``) directly in ``folder``."""
    out = [p.name for p in folder.glob("*.py") if p.name != "__init__.py"]
    out += [p.name + "/" for p in folder.iterdir() if (p / "__init__.py").exists()]
    return sorted(out)


def test_the_architecture_page_names_every_core_module_and_driver() -> None:
    core = [m for m in _modules(ROOT / "daemon") if m not in ("tracker/", "drivers/")]
    missing = [m for m in core if f"`{m}`" not in ARCH and f"`{m.rstrip('/')}" not in ARCH]
    assert missing == []
    drivers = _modules(ROOT / "daemon" / "drivers")
    assert [d for d in drivers if d.rstrip("/").removesuffix(".py") not in ARCH] == []


def test_the_readme_layout_names_every_driver_and_core_module() -> None:
    named = set(re.findall(r"`([\w/]+(?:\.py|/))`", LAYOUT))
    drivers = set(_modules(ROOT / "daemon" / "drivers"))
    assert drivers - named == set()
    core = {m for m in _modules(ROOT / "daemon") if m.endswith(".py")} - {"__main__.py",
                                                                       "argtypes.py",
                                                                       "capture.py",
                                                                       "logsetup.py"}
    assert core - named == set()


def test_no_page_names_a_module_that_is_gone() -> None:
    for text in (ARCH, LAYOUT):
        for name in re.findall(r"`(\w+\.py)`", text):
            hits = list(ROOT.glob(f"daemon/**/{name}")) + list(ROOT.glob(f"tools/{name}"))
            assert hits, f"{name} is named but does not exist"
