"""Imports point one way: each module of pidcrl imports only modules listed below it in the README's
Layout (bottom to top), function-level imports included, so the README's picture stays true."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).parents[1]
PACKAGE = ROOT / "pidcrl"


def _layout_order() -> list[str]:
    """The README's Layout block, bottom layer first: one top-level module or subpackage a line."""
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Layout", 1)[1].split("```", 2)[1]
    # A line's first column names one module or subpackage ("pidcrl/geometry.py", "pidcrl/envs/"),
    # or several modules of one layer ("pidcrl/recipe.py, cli.py, recipes/": recipes/ is not pidcrl's).
    order = []
    for line in block.splitlines():
        for path_name, listed_name in re.findall(r"pidcrl/(\w+)(?:\.py|/)|, (\w+)\.py", line.split("  ")[0]):
            order.append(path_name or listed_name)
    return order


def _pidcrl_imports(path: Path) -> list[tuple[str, int]]:
    """The top-level pidcrl modules a file imports, with the line of each import."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            parts = node.module.split(".")
            if parts[0] != "pidcrl":
                continue
            names = [parts[1]] if len(parts) > 1 else [alias.name for alias in node.names]
            found += [(name, node.lineno) for name in names]
        elif isinstance(node, ast.Import):
            found += [(alias.name.split(".")[1], node.lineno) for alias in node.names
                      if alias.name.startswith("pidcrl.")]
    return found


def test_the_layout_lists_every_module_once():
    order = _layout_order()
    modules = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    modules |= {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    assert len(order) == len(set(order)), order
    assert set(order) == modules, (sorted(modules - set(order)), sorted(set(order) - modules))


def test_imports_point_down_the_layout():
    position = {name: i for i, name in enumerate(_layout_order())}
    upward = []
    for path in PACKAGE.rglob("*.py"):
        relative = path.relative_to(PACKAGE)
        if relative.name == "__init__.py" and len(relative.parts) == 1:
            continue  # the package's own namespace re-exports everything
        me = relative.parts[0].removesuffix(".py")
        for name, line in _pidcrl_imports(path):
            if name in position and name != me and position[name] > position[me]:
                upward.append(f"{relative}:{line} imports pidcrl.{name}")
    assert not upward, "\n".join(upward)


def test_palette_training_does_not_import_the_transforms():
    for path in (PACKAGE / "palette").glob("*.py"):
        assert all(name != "transforms" for name, _ in _pidcrl_imports(path)), path
