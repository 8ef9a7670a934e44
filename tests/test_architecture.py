"""The package's layering (pyproject.toml [tool.importlinter], docs/architecture.md) and size rule hold.

``experiment > envs > plan > world | vae > core``: a module imports only layers below its own,
and the tasks never import the experiment layer. The second test plants an upward import in a
copy of the tree and checks that the contract catches it, so the first one cannot pass vacuously.
The size rule (no module over 500 lines, no function over 80 outside the kernels) is checked
with ``ast`` over ``mqvae_jax/``, ``envs/`` and ``scripts/``, and likewise shown to fail on a
planted long module and function.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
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
