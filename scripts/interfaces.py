"""Draw the package-level import graph of core / services / reeflift into docs/interfaces.md.

usage: python scripts/interfaces.py [--check]

Reads every module's source with `ast` (nothing is imported, so it runs without the project's dependencies):
each `import` and `from ... import` of the project's own modules, inside functions too (as grimp and the
cycle check in tests/test_architecture.py see them), becomes an arrow from the importing module's package
to the imported module's package. Writes, between the markers in docs/interfaces.md, a Mermaid diagram
(packages as nodes, the floors reeflift / services / core as subgraphs) and a table of every module with the
first sentence of its docstring. Packages and modules are found on disk, so new ones appear by themselves.
--check: write nothing, exit 1 when the file is not what the script would write.
"""
from __future__ import annotations

import argparse
import ast
import re
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "interfaces.md"
FLOORS = ("reeflift", "services", "core")  # top to bottom, as in .importlinter's layers contract
BEGIN = "<!-- scripts/interfaces.py: begin (generated, do not edit by hand) -->"
END = "<!-- scripts/interfaces.py: end -->"
MAX_SUMMARY = 160  # characters of a module's summary in the table


@dataclass(frozen=True)
class Module:
    name: str  # dotted, e.g. core.io.archive ("core.io" for core/io/__init__.py)
    path: Path
    is_package: bool

    @property
    def package(self) -> str:
        """The package the module belongs to: itself for a package's __init__, else its parent."""
        return self.name if self.is_package else self.name.rpartition(".")[0]


def find_modules(root: Path, floors=FLOORS) -> dict[str, Module]:
    """Every module under the floors' folders that is reachable as a package (each folder on the way has an
    __init__.py; node_modules and other folders without one are not Python packages)."""
    out: dict[str, Module] = {}
    for floor in floors:
        base = root / floor
        if not (base / "__init__.py").exists():
            continue
        stack = [base]
        while stack:
            folder = stack.pop()
            parts = folder.relative_to(root).parts
            for path in sorted(folder.iterdir()):
                if path.is_dir() and (path / "__init__.py").exists():
                    stack.append(path)
                elif path.suffix == ".py":
                    is_package = path.name == "__init__.py"
                    name = ".".join(parts if is_package else (*parts, path.stem))
                    out[name] = Module(name, path, is_package)
    return out


def imported_names(module: Module, tree: ast.Module) -> set[str]:
    """Dotted names the module imports (relative imports resolved), `from X import y` giving both X and X.y."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = module.package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, node.module] if node.module else anchor)
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names if a.name != "*")
    return names


def owner(name: str, modules: dict[str, Module]) -> Module | None:
    """The project's module a dotted name refers to (the longest prefix that is one), or None."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        found = modules.get(".".join(parts[:k]))
        if found is not None:
            return found
    return None


def package_edges(modules: dict[str, Module]) -> set[tuple[str, str]]:
    """(importing package, imported package) for every import between two different packages."""
    edges = set()
    for m in modules.values():
        tree = ast.parse(m.path.read_text(encoding="utf-8"), str(m.path))
        for name in imported_names(m, tree):
            target = owner(name, modules)
            if target is not None and target.package != m.package:
                edges.add((m.package, target.package))
    return edges


def summary(path: Path) -> str:
    """The first sentence of the module's docstring on one line, at most MAX_SUMMARY characters ('' without
    a docstring)."""
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    text = " ".join(doc.split("\n\n")[0].split())
    end = re.search(r"(?<!\be\.g)(?<!\bi\.e)\.(\s|$)", text)  # "e.g." and "i.e." end no sentence
    text = text[:end.start() + 1] if end else text
    if len(text) > MAX_SUMMARY:
        text = text[:text.rfind(" ", 0, MAX_SUMMARY - 4)] + " ..."
    return text.replace("|", "\\|")


def _node(package: str) -> str:
    return package.replace(".", "_")


def render(modules: dict[str, Module], root: Path = ROOT) -> str:
    """The generated block: the Mermaid diagram and the module table, markers included."""
    packages = sorted({m.package for m in modules.values()})
    edges = sorted(package_edges(modules))
    lines = [BEGIN, "", "```mermaid", "flowchart TB"]
    for floor in FLOORS:
        members = [p for p in packages if p.split(".")[0] == floor]
        if not members:
            continue
        lines.append(f"  subgraph floor_{floor}[\"{floor}\"]")
        lines += [f"    {_node(p)}[\"{p}\"]" for p in members]
        lines.append("  end")
    lines += [f"  {_node(a)} --> {_node(b)}" for a, b in edges]
    lines += ["```", "", f"{len(packages)} packages, {len(modules)} modules, {len(edges)} package-to-package imports "
              "(imports inside functions included).", "", "| module | what it holds |", "|---|---|"]
    for name in sorted(modules):
        m = modules[name]
        lines.append(f"| `{m.path.relative_to(root).as_posix()}` | {summary(m.path) or '(no docstring)'} |")
    lines += ["", END]
    return "\n".join(lines)


def updated(doc: str, block: str) -> str:
    """`doc` with the text between the markers (markers included) replaced by `block`."""
    start, stop = doc.find(BEGIN), doc.find(END)
    if start < 0 or stop < start:
        raise SystemExit(f"{DOC}: the markers {BEGIN!r} ... {END!r} are missing: put them where the diagram goes")
    return doc[:start] + block + doc[stop + len(END):]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when docs/interfaces.md is not current")
    args = ap.parse_args(argv)
    old = DOC.read_text(encoding="utf-8")
    new = updated(old, render(find_modules(ROOT)))
    if args.check:
        if new != old:
            print(f"{DOC.relative_to(ROOT)} is not current: run `python scripts/interfaces.py`", file=sys.stderr)
            return 1
        print(f"{DOC.relative_to(ROOT)} is current")
        return 0
    if new != old:
        DOC.write_text(new, encoding="utf-8")
    print(f"wrote {DOC.relative_to(ROOT)}" if new != old else f"{DOC.relative_to(ROOT)} was current")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
