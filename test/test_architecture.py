"""The layout's rules, checked on the source: who may import whom, and no import cycle.

* ``startracker_align/core/`` imports the standard library, numpy, scipy and PyYAML (the
  parameter and scenario files) only — nothing of the shell, nothing of ROS.
* ``msg_adapters/`` imports the standard library, numpy and the ROS message packages only —
  never ``startracker_align`` (its readers return plain arrays or its own records).
* No module of either package imports itself back through others: the import graph of both
  packages (every ``import``, module level or inside a function) has no cycle.

The graph is read with :mod:`ast` (nothing is imported), so the test also covers modules that
need ROS to import.
"""

from __future__ import annotations

import ast
from pathlib import Path
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('startracker_align', 'msg_adapters')
ROS_MESSAGE_PACKAGES = ('builtin_interfaces', 'std_msgs', 'geometry_msgs', 'sensor_msgs',
                        'diagnostic_msgs', 'visualization_msgs')
CORE_THIRD_PARTY = ('numpy', 'scipy', 'yaml')


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO_ROOT).with_suffix('')
    parts = list(rel.parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (``from x import y``: ``x`` and, when
    ``x.y`` is a module of ours, ``x.y``)."""
    name = _module_name(path)
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')
                base = base[:len(base) - node.level + 1]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ''
            found.add(mod)
            found.update(f'{mod}.{alias.name}' for alias in node.names)
    return found


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in sorted((REPO_ROOT / pkg).rglob('*.py'))]
    modules = {_module_name(p): p for p in files}
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}


def _third_party(path: Path) -> set[str]:
    return {i.split('.')[0] for i in _imports(path)
            if i and i.split('.')[0] not in sys.stdlib_module_names}


def test_the_graph_sees_every_module_of_both_packages() -> None:
    graph = _graph()
    assert 'startracker_align.core.engine' in graph and 'msg_adapters.star_cloud' in graph
    assert 'startracker_align.core.engine' in graph['startracker_align.feed']


def test_core_imports_nothing_of_the_shell_or_ros() -> None:
    for path in sorted((REPO_ROOT / 'startracker_align' / 'core').rglob('*.py')):
        outside = {i for i in _third_party(path)
                   if i not in CORE_THIRD_PARTY and i != 'startracker_align'}
        assert not outside, f'{path.name} imports {sorted(outside)}'
        ours = {i for i in _imports(path) if i.startswith('startracker_align')}
        shell = {i for i in ours if not i.startswith('startracker_align.core')
                 and i != 'startracker_align'}
        assert not shell, f'{path.name} imports the shell: {sorted(shell)}'


def test_msg_adapters_import_nothing_of_startracker_align() -> None:
    for path in sorted((REPO_ROOT / 'msg_adapters').rglob('*.py')):
        third = _third_party(path)
        assert 'startracker_align' not in third, f'{path.name} imports startracker_align'
        assert third <= {'numpy', 'msg_adapters', *ROS_MESSAGE_PACKAGES}, (
            f'{path.name} imports {sorted(third)}')


def test_import_graph_has_no_cycle() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            # a package's __init__ importing its own submodules is how a package re-exports;
            # a submodule importing a sibling through the package is a real edge
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                pytest.fail('import cycle: ' + ' -> '.join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
