"""The import graph's shape: the contracts in `.importlinter` (floors, a pure core, a store below the routes) and
no import cycles between the project's modules, imports inside functions included (grimp reads them all)."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("interfaces_script", ROOT / "scripts" / "interfaces.py")
interfaces = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = interfaces  # dataclasses look their module up there
_spec.loader.exec_module(interfaces)


def strongly_connected(graph: grimp.ImportGraph) -> list[frozenset[str]]:
    """The graph's strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    counter = 0
    for start in sorted(graph.modules):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.find_modules_directly_imported_by(start))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = set()
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.add(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    found.append(frozenset(comp))
    return found


def test_strongly_connected_finds_a_hand_built_cycle():
    graph = grimp.ImportGraph()
    for m in ("a", "b", "c", "d"):
        graph.add_module(m)
    graph.add_import(importer="a", imported="b")
    graph.add_import(importer="b", imported="c")
    graph.add_import(importer="c", imported="a")
    graph.add_import(importer="c", imported="d")
    assert strongly_connected(graph) == [frozenset({"a", "b", "c"})]


def test_import_contracts_are_kept(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert lint_imports(config_filename=str(ROOT / ".importlinter"), no_cache=True) == 0


def test_no_import_cycles(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))
    cycles = strongly_connected(grimp.build_graph("core", "services", "reeflift", cache_dir=None))
    assert cycles == [], f"import cycles: {[sorted(c) for c in cycles]}"


def test_docs_interfaces_draws_the_current_modules():
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "interfaces.py"), "--check"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_interfaces_script_finds_packages_and_imports(tmp_path):
    """New packages and modules appear by themselves; relative and function-level imports are arrows;
    imports inside one package and of other libraries are not; a folder without __init__.py is no package."""
    files = {
        "core/__init__.py": '"""The core. More text."""',
        "core/a.py": '"""Module a: e.g. this, i.e. that. Second sentence."""\nimport numpy\nfrom core import b\n',
        "core/b.py": "",
        "core/io/__init__.py": "",
        "core/io/x.py": "from ..a import f\nfrom . import y\n",
        "core/io/y.py": "def g():\n    import core.io.x\n",
        "services/__init__.py": "",
        "services/api/__init__.py": "",
        "services/api/r.py": "def h():\n    from core.io.x import k\n",
        "services/web/node_modules/pkg/index.py": "import services.api.r\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    modules = interfaces.find_modules(tmp_path)
    assert sorted(modules) == ["core", "core.a", "core.b", "core.io", "core.io.x", "core.io.y", "services",
                               "services.api", "services.api.r"]
    assert interfaces.package_edges(modules) == {("core.io", "core"), ("services.api", "core.io")}
    assert interfaces.summary(tmp_path / "core/a.py") == "Module a: e.g. this, i.e. that."
    block = interfaces.render(modules, tmp_path)
    assert "services_api --> core_io" in block and '| `core/b.py` | (no docstring) |' in block
    doc = f"intro\n{interfaces.BEGIN}\nold\n{interfaces.END}\nafter\n"
    assert interfaces.updated(doc, block) == f"intro\n{block}\nafter\n"


OWN_PACKAGES = ("core", "services", "reeflift")


def unexplained_function_imports(root: Path) -> list[str]:
    """`path:line` of every import of the project's own modules inside a function that says nowhere why: neither a
    comment on its line or the line above, nor a `# Deferred imports:` comment in its module giving the reason."""
    import ast

    found = []
    for package in OWN_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            text = path.read_text()
            if "# Deferred imports:" in text:
                continue
            lines = text.splitlines()
            for fn in ast.walk(ast.parse(text)):
                if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for node in ast.walk(fn):
                    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                        names = [node.module]
                    elif isinstance(node, ast.Import):
                        names = [a.name for a in node.names]
                    else:
                        continue
                    if not any(n.split(".")[0] in OWN_PACKAGES for n in names):
                        continue
                    above = lines[node.lineno - 2].strip() if node.lineno > 1 else ""
                    if "#" not in lines[node.lineno - 1] and not above.startswith("#"):
                        found.append(f"{path.relative_to(root)}:{node.lineno}")
    return found


def test_imports_inside_functions_say_why():
    """Imports sit at the top of modules, where the graph can be read, unless a comment says why not (a heavy
    library kept out of a light process, a cycle-free late import)."""
    assert unexplained_function_imports(ROOT) == []


def test_the_import_rule_finds_an_unexplained_import(tmp_path):
    (tmp_path / "core").mkdir()
    (tmp_path / "core" / "a.py").write_text("def f():\n    from core import b\n    return b\n")
    (tmp_path / "core" / "c.py").write_text("def f():\n    # cycle: b imports c\n    from core import b\n")
    assert unexplained_function_imports(tmp_path) == ["core/a.py:2"]


def test_the_api_starts_without_the_heavy_libraries(tmp_path):
    """The API's routes import core's file formats and exports, not its maths: an API process built by
    `create_app` (all routers included) has loaded neither Open3D nor torch (each ~200 MB of RSS per API
    process). core.exchange.geotiff once pulled Open3D in through its ortho renderer."""
    code = ("import sys\nfrom services.api.app import create_app\nfrom services.settings import Settings\n"
            f"create_app(Settings(database_url='sqlite:///{tmp_path}/db.sqlite', storage_dir='{tmp_path}/store'))\n"
            "print(sorted(m for m in ('open3d', 'torch', 'torchvision', 'matplotlib') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
