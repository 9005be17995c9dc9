"""The project's static checks, run as part of the test command (ruff lint, mypy on every
package: pyproject.toml [tool.mypy] files), and the CLI's help as a subprocess."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def run(*cmd: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_ruff_lint_is_clean():
    out = run(str(BIN / "ruff"), "check", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_on_every_package():
    out = run(sys.executable, "-m", "mypy")
    assert out.returncode == 0, out.stdout + out.stderr


def test_cli_help_explains_commands():
    out = run(sys.executable, "-m", "deploy.cli", "--help", timeout=60)
    assert out.returncode == 0 and "reference" in out.stdout
    out = run(sys.executable, "-m", "deploy.cli", "reference", "--help", timeout=60)
    assert out.returncode == 0 and "--trajectory" in out.stdout and "--scheme" in out.stdout


ROLES = ("supervisor", "dynamics_server", "joint_controllers", "plant_sim")


def test_roles_share_only_bus():
    """No role imports another role's package (deploy/ is the only composition root)."""
    import ast

    for role in ROLES:
        for path in (ROOT / role).rglob("*.py"):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                for name in names:
                    top = name.split(".")[0]
                    assert top not in (set(ROLES) - {role}) | {"deploy"}, f"{path}: imports {name}"
