"""The import rules of docs/architecture.md, read from the code itself:

- ``app/`` (the server) never imports ``trainer/`` (torch, SB3, MuJoCo);
- ``trainer/`` imports from ``app/`` only its contract and data layer: ``app.contract``
  (settings, presets, env ids, budgets, charts), ``app.models``, ``app.db``,
  ``app.settings``, ``app.auth`` (labellers and their tokens) and ``app.quality``
  (labellers' reliability, which weighs their labels in the reward fit);
- ``app.contract`` imports nothing else of preflab but itself and ``app.settings``;
- Ray (an optional extra) is imported by ``trainer/bench/on_ray.py`` only, inside its
  functions: the server, the worker and ``preflab up`` never load it; likewise Minari (the
  optional extra ``preflab[minari]``), by ``trainer/minari_export.py`` only.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAINER_MAY_USE = ("app.contract", "app.models", "app.db", "app.settings", "app.auth", "app.quality")


def _imports(package: str) -> list[tuple[str, str]]:
    """(file, imported module) for every import in ``package``, inside functions too."""
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out += [(str(path.relative_to(ROOT)), alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                out.append((str(path.relative_to(ROOT)), node.module))
    return out


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_server_never_imports_the_trainer():
    assert [(f, m) for f, m in _imports("app") if _within(m, ("trainer",))] == []


def test_the_trainer_uses_only_the_contract_and_data_layer_of_the_server():
    offenders = [(f, m) for f, m in _imports("trainer") if _within(m, ("app",)) and not _within(m, TRAINER_MAY_USE)]
    assert offenders == [], "trainer/ may import only " + ", ".join(TRAINER_MAY_USE)


def test_the_contract_stands_on_its_own():
    offenders = [
        (f, m)
        for f, m in _imports("app/contract")
        if _within(m, ("app", "trainer", "preflab")) and not _within(m, ("app.contract", "app.settings"))
    ]
    assert offenders == []


@pytest.mark.parametrize(
    ("package", "user"), [("ray", "trainer/bench/on_ray.py"), ("minari", "trainer/minari_export.py")]
)
def test_an_optional_extra_is_imported_by_its_one_module_and_only_when_it_runs(package, user):
    users = sorted({f for pkg in ("app", "trainer", "preflab") for f, m in _imports(pkg) if _within(m, (package,))})
    assert users == [user]
    top_level = [n for n in ast.parse((ROOT / users[0]).read_text()).body if isinstance(n, ast.Import | ast.ImportFrom)]
    assert not [n for n in top_level if any(_within(a.name, (package,)) for a in n.names) or (
        isinstance(n, ast.ImportFrom) and _within(n.module or "", (package,)))]  # fmt: skip
