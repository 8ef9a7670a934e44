"""The package's layering (pyproject.toml [tool.importlinter], docs/architecture.md) and size rule hold.

``experiment > envs > plan > world | vae > core``: a module imports only layers below its own,
and the tasks never import the experiment layer. The second test plants an upward import in a
copy of the tree and checks that the contract catches it, so the first one cannot pass vacuously.
The size rule (no module over 500 lines, no function over 80 outside the kernels) is checked
with ``ast`` over ``mqvae_jax/``, ``envs/`` and ``scripts/``, and likewise shown to fail on a
planted long module and function.

No import cycles among the modules of ``mqvae_jax`` and ``envs``: grimp's import graph, with
the imports inside functions and under ``TYPE_CHECKING`` counted (they are dependencies all the
same), has no strongly connected component of more than one module, and the check reports the
cycles planted in a copy of the tree. An explicit import is an edge, a package's ``__init__``
importing its submodules included, so ``from mqvae_jax.world import X`` inside a submodule of
``mqvae_jax.world`` is a cycle (import from the defining submodule instead). The implicit
import of a package by the import of one of its submodules is not an edge: every package that
re-exports its submodules' names would otherwise be a cycle.
"""

from __future__ import annotations

import ast
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint(tree: Path) -> subprocess.CompletedProcess:
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(config_filename='pyproject.toml'))"
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, timeout=300)


def _copy(tmp_path: Path) -> Path:
    for name in ("mqvae_jax", "envs"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def test_layer_contracts_are_kept():
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


def test_an_upward_import_breaks_the_contract(tmp_path):
    tree = _copy(tmp_path)
    with open(tree / "mqvae_jax" / "core" / "latent.py", "a") as f:
        f.write("\nfrom mqvae_jax.plan import cem as _upward  # noqa: E402,F401\n")
    out = _lint(tree)
    assert out.returncode != 0
    assert "mqvae_jax.core.latent -> mqvae_jax.plan.cem" in out.stdout


# The size rule of docs/architecture.md: no module over MAX_MODULE_LINES lines and no function
# over MAX_FUNCTION_LINES lines, outside the kernels named here (a kernel is one program: its
# body is not split into calls). A new exception is added here by name, so it is reviewed.
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
SIZE_CHECKED = ("mqvae_jax", "envs", "scripts")
KERNELS = {("mqvae_jax/world/pallas_rollout.py", "_rollout_kernel")}


def _size_violations(root: Path) -> list[str]:
    """Every module over the line limit and every function (methods and nested ones included)
    over its limit, under the checked folders of ``root``, the kernels left out."""
    out = []
    for top in SIZE_CHECKED:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            src = path.read_text()
            n = len(src.splitlines())
            if n > MAX_MODULE_LINES:
                out.append(f"{rel}: {n} lines (module limit {MAX_MODULE_LINES})")
            for node in ast.walk(ast.parse(src, filename=rel)):
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or (rel, node.name) in KERNELS:
                    continue
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    out.append(f"{rel}:{node.lineno} {node.name}: {length} lines (function limit {MAX_FUNCTION_LINES})")
    return out


def test_no_module_or_function_is_over_the_size_limit():
    problems = _size_violations(ROOT)
    assert not problems, "over the size limits of docs/architecture.md:\n" + "\n".join(problems)
    for rel, name in KERNELS:  # the allow-list names only functions that exist
        tree = ast.parse((ROOT / rel).read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == name for n in tree.body), f"{rel}: no kernel {name}"


def test_the_size_check_catches_a_long_module_and_a_long_function(tmp_path):
    for top in SIZE_CHECKED:
        (tmp_path / top).mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "envs" / "long_function.py").write_text(f"def too_long():\n{body}\n")
    (tmp_path / "scripts" / "long_module.py").write_text("x = 0\n" * (MAX_MODULE_LINES + 1))
    kernel = tmp_path / "mqvae_jax" / "world"
    kernel.mkdir()
    (kernel / "pallas_rollout.py").write_text(f"def _rollout_kernel():\n{body}\n")  # as long, but allowed
    problems = _size_violations(tmp_path)
    assert len(problems) == 2, problems
    assert problems[0].startswith("envs/long_function.py:1 too_long: 81 lines")
    assert problems[1].startswith(f"scripts/long_module.py: {MAX_MODULE_LINES + 1} lines")


# --------------------------------------------------------------------------- import cycles

# Run in a process of its own, so that grimp reads the tree on that process's path (a copy under
# tmp_path), not the packages this one has imported.
_GRAPH_SCRIPT = """
import json, grimp
g = grimp.build_graph("mqvae_jax", "envs", include_external_packages=False, exclude_type_checking_imports=False,
                      cache_dir=None)
print(json.dumps({m: {t: sorted({d["line_number"] for d in g.get_import_details(importer=m, imported=t)})
                      for t in g.find_modules_directly_imported_by(m)} for m in g.modules}))
"""


def _import_graph(tree: Path) -> dict[str, dict[str, list[int]]]:
    """``{module: {imported module: [lines]}}`` over the modules of mqvae_jax and envs under ``tree``,
    the imports inside functions and under ``TYPE_CHECKING`` included."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", _GRAPH_SCRIPT], cwd=tree, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _strongly_connected(graph: dict[str, list[str]]) -> list[list[str]]:
    """The strongly connected components of ``graph`` (Tarjan's algorithm, iterative, so a deep
    import chain cannot hit the recursion limit), each sorted."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        return v, iter(sorted(graph.get(v, ())))

    for root in sorted(graph):
        if root in index:
            continue
        work = [visit(root)]
        while work:
            v, successors = work[-1]
            for w in successors:
                if w not in index:
                    work.append(visit(w))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:  # every successor of v done
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while not component or component[-1] != v:
                        component.append(stack.pop())
                        on_stack.discard(component[-1])
                    components.append(sorted(component))
    return components


def _import_cycles(tree: Path) -> list[tuple[tuple[str, ...], str]]:
    """Every import cycle under ``tree``: ``(modules, the imports between them as "importer:lines
    -> imported")`` for each component of more than one module (or a module importing itself)."""
    graph = _import_graph(tree)
    cycles = []
    for component in _strongly_connected({m: list(targets) for m, targets in graph.items()}):
        inside = set(component)
        edges = [f"{m}:{','.join(map(str, lines))} -> {t}"
                 for m in component for t, lines in sorted(graph[m].items()) if t in inside]
        if len(component) > 1 or edges:
            cycles.append((tuple(component), "; ".join(edges)))
    return cycles


def test_no_module_imports_itself_through_others():
    cycles = _import_cycles(ROOT)
    assert not cycles, "import cycles (imports inside functions and under TYPE_CHECKING count):\n" + "\n".join(
        f"{' <-> '.join(members)}: {edges}" for members, edges in cycles)


def test_the_cycle_check_reports_planted_cycles(tmp_path):
    tree = _copy(tmp_path)
    core, world, reach = tree / "mqvae_jax" / "core", tree / "mqvae_jax" / "world", tree / "envs" / "stretch_reach"
    # an import inside a function, closing a cycle with a module-level one
    with open(core / "tsallis.py", "a") as f:
        f.write("\n\ndef _planted():\n    from mqvae_jax.core import latent\n\n    return latent\n")
    with open(core / "latent.py", "a") as f:
        f.write("\nfrom mqvae_jax.core import tsallis as _planted  # noqa: E402,F401\n")
    # a TYPE_CHECKING import back to a module that imports this one (env imports render)
    with open(reach / "render.py", "a") as f:
        f.write("\nfrom typing import TYPE_CHECKING  # noqa: E402\n\nif TYPE_CHECKING:\n"
                "    from envs.stretch_reach.env import StretchReachEnv  # noqa: F401\n")
    # a submodule importing from its own package's __init__, which imports the submodule
    with open(world / "training.py", "a") as f:
        f.write("\nfrom mqvae_jax.world import WorldModel as _planted  # noqa: E402,F401\n")
    cycles = {members: edges for members, edges in _import_cycles(tree)}
    for a, b in (("mqvae_jax.core.latent", "mqvae_jax.core.tsallis"),
                 ("envs.stretch_reach.env", "envs.stretch_reach.render"),
                 ("mqvae_jax.world", "mqvae_jax.world.training")):
        found = [(m, e) for m, e in cycles.items() if a in m and b in m]
        assert len(found) == 1, (a, b, cycles)
        assert f"{b}:" in found[0][1] and f"-> {a}" in found[0][1], found


def test_the_component_search_finds_nested_and_separate_cycles():
    graph = {"a": ["b"], "b": ["c"], "c": ["a", "d"], "d": ["e"], "e": ["d"], "f": ["a"], "g": ["g"]}
    assert sorted(_strongly_connected(graph)) == [["a", "b", "c"], ["d", "e"], ["f"], ["g"]]


# --------------------------------------------------------------------------- reasons for local imports

# Comment directives that say nothing about why: what is left of a comment without them must
# hold a word for the comment to be a reason.
_DIRECTIVES = re.compile(r"noqa(:\s*[A-Z]+[0-9]+(\s*,\s*[A-Z]+[0-9]+)*)?|type:\s*ignore(\[[^\]]*\])?"
                         r"|pragma:\s*no\s+(cover|branch)|fmt:\s*(on|off|skip)|isort:\s*skip")


def _is_reason(comment: str) -> bool:
    return re.search(r"[A-Za-z]{2,}", _DIRECTIVES.sub("", comment.lstrip("#"))) is not None


def _local_imports(tree: ast.AST):
    """The ``import`` statements inside a function, lambda or class body (not run at import time
    of the module, or not at its top level)."""
    def walk(node, local):
        for child in ast.iter_child_nodes(node):
            if local and isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child
            yield from walk(child, local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda,
                                                               ast.ClassDef)))
    return walk(tree, False)


def _local_imports_without_reason(root: Path, tops=("mqvae_jax", "envs")) -> dict[str, list[int]]:
    """``{file: [line, ...]}`` of the imports inside functions or classes under ``tops`` of ``root``
    with no reason comment on their lines or on the line above (a bare ``noqa`` is no reason)."""
    out = {}
    for top in tops:
        for path in sorted((root / top).rglob("*.py")):
            src = path.read_text()
            comments = {tok.start[0]: tok.string for tok in tokenize.generate_tokens(io.StringIO(src).readline)
                        if tok.type == tokenize.COMMENT}
            bare = [node.lineno for node in _local_imports(ast.parse(src))
                    if not any(_is_reason(comments.get(n, "")) for n in range(node.lineno - 1, node.end_lineno + 1))]
            if bare:
                out[path.relative_to(root).as_posix()] = sorted(bare)
    return out


def test_the_reason_check_finds_local_imports_without_a_reason(tmp_path):
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "m.py").write_text(
        "import os  # module level: not checked\n"
        "\n"
        "def f():\n"
        "    import json\n"                              # 4: no comment
        "    import re  # noqa: F401\n"                   # 5: a directive only
        "    # tqdm pulls in a lot; only a progress bar needs it\n"
        "    import tqdm\n"                              # 7: reason on the line above
        "    from math import (  # the C library, loaded on first use\n"
        "        pi,\n"
        "    )\n"
        "    g = lambda: __import__('x')\n"
        "    return json, re, tqdm, pi, g\n"
        "\n"
        "class C:\n"
        "    import sys\n"                               # 15: in a class body
        "    def m(self):\n"
        "        import io  # noqa: F401 - a StringIO for the doctest\n"  # a directive and a reason
        "        return io\n")
    assert _local_imports_without_reason(tmp_path, tops=("envs",)) == {"envs/m.py": [4, 5, 15]}


def test_every_local_import_in_the_packages_says_why_it_is_local():
    assert _local_imports_without_reason(ROOT) == {}
