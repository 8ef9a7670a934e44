"""The package's layering (pyproject.toml [tool.importlinter], docs/architecture.md) holds.

``experiment > envs > plan > world | vae > core``: a module imports only layers below its own,
and the tasks never import the experiment layer. The second test plants an upward import in a
copy of the tree and checks that the contract catches it, so the first one cannot pass vacuously.
"""

from __future__ import annotations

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
