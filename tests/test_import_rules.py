"""The rules of the house about imports, read from the source with ``ast``.

- ``daemon/tracker/`` imports nothing of the project but itself;
- nothing outside ``daemon/drivers/`` imports a driver: the registry finds them;
- drivers import the core and helper modules (usb), never each other.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names, at any depth of the file)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


def test_the_tracker_imports_nothing_of_the_project() -> None:
    for path in (REPO / "daemon" / "tracker").rglob("*.py"):
        bad = {m for m in imports(path) if m.startswith(("daemon", "tools"))
               and not m.startswith("daemon.tracker")}
        assert not bad, f"{rel(path)} imports {sorted(bad)}"


def test_only_the_registry_finds_drivers() -> None:
    core = [p for p in (REPO / "daemon").rglob("*.py") if "drivers" not in p.parts]
    for path in [*core, *(REPO / "tools").rglob("*.py")]:
        bad = {m for m in imports(path) if m.startswith("daemon.drivers")}
        assert not bad, f"{rel(path)} imports {sorted(bad)}"


def declares_driver(path: Path) -> bool:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return any(isinstance(n, ast.Assign | ast.AnnAssign) and any(
        isinstance(t, ast.Name) and t.id == "DRIVER"
        for t in (n.targets if isinstance(n, ast.Assign) else [n.target])) for n in tree.body)


def test_drivers_never_import_each_other() -> None:
    """A driver may use a helper module of the package (usb), never another driver."""
    drivers = REPO / "daemon" / "drivers"
    named = {}
    for path in drivers.rglob("*.py"):
        parts = path.relative_to(drivers).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts and declares_driver(path):
            named[".".join(("daemon", "drivers", *parts))] = path
    assert {"daemon.drivers.phantom", "daemon.drivers.http", "daemon.drivers.featurelog"} \
        <= set(named)
    for path in drivers.rglob("*.py"):
        top = path.relative_to(drivers).parts[0].removesuffix(".py")
        own = f"daemon.drivers.{top}"
        others = {m for m in imports(path) for d in named
                  if (m == d or m.startswith(d + ".")) and d != own}
        assert not others, f"{rel(path)} imports the drivers {sorted(others)}"


def test_every_package_is_installed() -> None:
    """pyproject lists the packages by name: a new driver package must be in it, or an
    installed daemon (make install) would not find that driver."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts)
             for root in ("daemon", "tools") for p in (REPO / root).rglob("__init__.py")}
    assert found <= listed, f"pyproject.toml lacks {sorted(found - listed)}"
