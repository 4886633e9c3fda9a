"""The import rules of docs/architecture.md, checked on the source: the folders are the
architecture.

Every import is resolved to an absolute module name first, relative ones included
(``from . import x`` in ``server/devices/ndi.py`` is ``server.devices.x``), so a rule cannot be
dodged by writing an import relatively. Two views are checked:

* direct: what a file names in any ``import`` statement (also under ``if TYPE_CHECKING:`` and
  inside functions);
* reachable: what importing a module runs, following the repository's own modules (parent
  packages' ``__init__`` included, ``if TYPE_CHECKING:`` blocks excluded), so a pure module
  cannot reach asyncio through a helper module either.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STDLIB = set(sys.stdlib_module_names)
PACKAGES = ("protocol", "devices", "server", "clients")

PURE_PIPELINES = (
    "server/calibration",
    "server/navigation",
    "server/planning",
    "server/avatar",
    "server/execution",
    "server/workflow",
)
PURE_FORBIDDEN_TOP = {"asyncio", "socket", "pydantic", "uvloop", "protocol"}
PURE_FORBIDDEN_MODULES = {"server.app", "server.session"}

CODECS = (
    "devices/ndi/connection.py",
    "devices/ndi/state.py",
    "devices/ndi/commands.py",
    "devices/ndi/crc.py",
    "devices/ndi/events.py",
    "devices/ndi/tracking.py",
    "devices/iiwa/messages.py",
    "devices/iiwa/session.py",
    "devices/iiwa/guard.py",
    "devices/iiwa/follower.py",
    "devices/iiwa/trajectory.py",
    "devices/clicker/codec.py",
    "devices/clicker/receiver.py",
    "devices/clicker/events.py",
    "protocol/codec.py",
    "protocol/framing.py",
)
CODEC_FORBIDDEN_TOP = {"asyncio", "socket", "uvloop", "selectors"}


# -- resolving imports -----------------------------------------------------------------------------
def module_name(path: Path, root: Path = ROOT) -> str:
    """``server/devices/ndi.py`` -> ``server.devices.ndi``; ``pkg/__init__.py`` -> ``pkg``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_of(path: Path, root: Path = ROOT) -> str:
    """The package a relative import in ``path`` starts from (level 1)."""
    name = module_name(path, root)
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def resolve_from(path: Path, module: str | None, level: int, root: Path = ROOT) -> str:
    """The absolute module of ``from <level dots><module> import ...`` written in ``path``."""
    if level == 0:
        assert module is not None
        return module
    pkg = package_of(path, root)
    base = pkg.split(".") if pkg else []
    up = level - 1
    if up >= len(base):
        raise ImportError(f"{path}: relative import beyond the top package")
    base = base[: len(base) - up] if up else base
    return ".".join([*base, *([module] if module else [])])


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _walk(node: ast.AST, runtime_only: bool) -> Iterator[ast.AST]:
    for child in ast.iter_child_nodes(node):
        if runtime_only and isinstance(child, ast.If) and _is_type_checking(child):
            yield from (n for stmt in child.orelse for n in _walk_self(stmt, runtime_only))
            continue
        yield child
        yield from _walk(child, runtime_only)


def _walk_self(node: ast.AST, runtime_only: bool) -> Iterator[ast.AST]:
    yield node
    yield from _walk(node, runtime_only)


@cache
def file_imports(path: Path, runtime_only: bool = False, root: Path = ROOT) -> frozenset[str]:
    """Absolute names of every module ``path`` imports. For ``from m import a`` both ``m`` and,
    when it is a module of this repository, ``m.a``."""
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in _walk(tree, runtime_only):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = resolve_from(path, node.module, node.level, root)
            names.add(base)
            for a in node.names:
                sub = f"{base}.{a.name}"
                if module_path(sub, root) is not None:
                    names.add(sub)
    return frozenset(names)


@cache
def module_path(name: str, root: Path = ROOT) -> Path | None:
    """The file of a module of this repository, or None (third-party, stdlib, or a name)."""
    if not name or name.split(".")[0] not in PACKAGES:
        return None
    rel = Path(*name.split("."))
    for cand in (root / rel.with_suffix(".py"), root / rel / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def reachable(path: Path) -> dict[str, str]:
    """Every module that importing ``path`` runs: name -> the repository module that imports it."""
    seen: dict[str, str] = {}
    me = module_name(path)
    todo = [(p, me) for p in _with_parents(me)]
    while todo:
        name, via = todo.pop()
        if name in seen:
            continue
        seen[name] = via
        p = module_path(name)
        if p is None:
            continue
        for imp in file_imports(p, runtime_only=True):
            for n in _with_parents(imp):
                if n not in seen:
                    todo.append((n, name))
    return seen


def chains(seen: dict[str, str], bad: set[str]) -> list[str]:
    """``asyncio <- server.hub <- server.avatar.x`` for each offending module."""
    out = []
    for name in sorted(bad):
        chain = [name]
        while seen.get(chain[-1], chain[-1]) != chain[-1]:
            chain.append(seen[chain[-1]])
        out.append(" <- ".join(chain))
    return out


def python_files(folder: str) -> list[Path]:
    return sorted(p for p in (ROOT / folder).rglob("*.py") if ".venv" not in p.parts)


def imports(folder: str) -> dict[Path, frozenset[str]]:
    return {p: file_imports(p) for p in python_files(folder)}


def top(name: str) -> str:
    return name.split(".")[0]


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


# -- the resolver itself ---------------------------------------------------------------------------
def test_relative_imports_resolve_to_absolute_modules() -> None:
    ndi = ROOT / "server/devices/ndi.py"
    pkg_init = ROOT / "server/devices/__init__.py"
    assert resolve_from(ndi, "base", 1) == "server.devices.base"
    assert resolve_from(ndi, None, 1) == "server.devices"
    assert resolve_from(ndi, "app", 2) == "server.app"
    assert resolve_from(pkg_init, "base", 1) == "server.devices.base"
    assert resolve_from(pkg_init, "config", 2) == "server.config"
    assert resolve_from(ndi, "x", 0) == "x"
    with pytest.raises(ImportError):
        resolve_from(ndi, "x", 4)


def test_relative_imports_are_seen(tmp_path: Path) -> None:
    pkg = tmp_path / "server" / "devices"
    pkg.mkdir(parents=True)
    for f in ("server/__init__.py", "server/devices/__init__.py", "server/devices/base.py"):
        (tmp_path / f).write_text("")
    (tmp_path / "server/session.py").write_text("")
    probe = pkg / "probe.py"
    probe.write_text(
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "from . import base\n"
        "from ..session import ClientSession\n"
        "if TYPE_CHECKING:\n"
        "    from ..app import Daemon\n"
        "else:\n"
        "    from .. import config\n"
        "def f():\n"
        "    import asyncio\n"
    )
    every = file_imports(probe, root=tmp_path)
    runtime = file_imports(probe, runtime_only=True, root=tmp_path)
    assert {"server.devices", "server.devices.base", "server.session", "server.app"} <= every
    assert "server.config" not in every  # a name of ``server``: no such module in the probe tree
    assert {"server", "asyncio", "server.session"} <= runtime
    assert "server.app" not in runtime  # only under TYPE_CHECKING


# -- the rules -------------------------------------------------------------------------------------
def test_protocol_imports_only_pydantic_and_msgpack() -> None:
    allowed = STDLIB | {
        "pydantic",
        "pydantic_core",
        "msgpack",
        "ormsgpack",
        "annotated_types",
        "protocol",
    }
    for path, names in imports("protocol").items():
        bad = {n for n in names if top(n) not in allowed}
        assert not bad, f"{rel(path)} imports {bad}"


def test_unity_stub_imports_only_protocol() -> None:
    allowed = STDLIB | {"msgpack", "protocol", "clients"}
    for path, names in imports("clients/unity_stub").items():
        bad = {n for n in names if top(n) not in allowed}
        bad |= {n for n in names if top(n) == "clients" and not n.startswith("clients.unity_stub")}
        assert not bad, f"{rel(path)} imports {bad}"


def test_devices_never_import_server() -> None:
    for path, names in imports("devices").items():
        bad = {n for n in names if top(n) == "server"}
        assert not bad, f"{rel(path)} imports {bad}"
        seen = reachable(path)
        via = {n for n in seen if top(n) == "server"}
        assert not via, f"importing {rel(path)} runs {chains(seen, via)}"


def _pure_violations(names: frozenset[str] | set[str]) -> set[str]:
    return {
        n
        for n in names
        if top(n) in PURE_FORBIDDEN_TOP
        or any(n == m or n.startswith(m + ".") for m in PURE_FORBIDDEN_MODULES)
    }


@pytest.mark.parametrize("folder", PURE_PIPELINES)
def test_pure_pipelines_know_nothing_of_asyncio_sockets_pydantic_or_the_protocol(
    folder: str,
) -> None:
    if not (ROOT / folder).is_dir():
        pytest.skip(f"{folder} does not exist yet; the rule applies once it does")
    for path in python_files(folder):
        bad = _pure_violations(file_imports(path))
        assert not bad, f"{rel(path)} imports {bad}"
        seen = reachable(path)
        via = _pure_violations(set(seen))
        assert not via, f"importing {rel(path)} runs {chains(seen, via)}"


def test_pure_rule_catches_what_it_must() -> None:
    assert _pure_violations({"server.app", "server.session", "protocol.messages"}) == {
        "server.app",
        "server.session",
        "protocol.messages",
    }
    assert _pure_violations({"asyncio.events", "pydantic", "uvloop", "socket"}) == {
        "asyncio.events",
        "pydantic",
        "uvloop",
        "socket",
    }
    assert not _pure_violations({"numpy", "scipy.spatial", "server.transforms", "server.apps"})


@pytest.mark.parametrize("codec", CODECS)
def test_codecs_import_no_asyncio_or_socket(codec: str) -> None:
    path = ROOT / codec
    assert path.is_file(), f"{codec} is listed as a codec but does not exist"
    bad = {n for n in file_imports(path) if top(n) in CODEC_FORBIDDEN_TOP}
    assert not bad, f"{codec} imports {bad}"
    seen = reachable(path)
    via = {n for n in seen if top(n) in CODEC_FORBIDDEN_TOP}
    assert not via, f"importing {codec} runs {chains(seen, via)}"


def test_reachable_follows_the_repository_modules() -> None:
    # the NDI adapter reaches the driver (asyncio) and the codec below it: the walk is real
    r = reachable(ROOT / "server/devices/ndi.py")
    assert {"devices.ndi.driver", "devices.ndi.connection", "devices.ndi.crc", "asyncio"} <= set(r)
    assert r["devices.ndi.crc"].startswith("devices.ndi.")  # reached through the codec modules
    # parent packages run first
    assert {"server", "server.devices", "devices", "devices.ndi"} <= set(r)
