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


#: what each room of bus/ may import of bus/ besides itself: only the rooms below it
BUS_ROOMS = {
    "errors": set(),
    "model": {"errors"},
    "wire": {"errors", "model"},
    "can": {"errors", "model", "wire"},
    "transports": {"errors", "model", "wire", "can"},
    "lifecycle": {"errors", "model", "wire"},
    "node": {"errors", "model", "wire", "transports", "lifecycle"},
}
#: known inversions, to undo (issue #17): the configuration checks its link and fault specs with
#: the transports' own parsers (imported lazily inside RuntimeConfig's checks)
ROOM_EXCEPTIONS = {
    ("model/config.py", "bus.transports.can_transport"),
    ("model/config.py", "bus.transports.faults"),
}


def test_bus_rooms_import_only_the_rooms_below_them():
    import ast

    for path in (ROOT / "bus").rglob("*.py"):
        first = path.relative_to(ROOT / "bus").parts[0]
        if first == "__init__.py":
            continue
        room = first.removesuffix(".py")
        assert room in BUS_ROOMS, f"{path}: a room of bus/ not in BUS_ROOMS"
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] if node.module != "bus" else [f"bus.{a.name}" for a in node.names]
            for name in names:
                parts = name.split(".")
                known = (str(path.relative_to(ROOT / "bus")), name) in ROOM_EXCEPTIONS
                if parts[0] == "bus" and len(parts) > 1 and parts[1] != room and not known:
                    assert parts[1] in BUS_ROOMS[room], f"{path}: bus.{room} imports {name}"


#: the packages the size limits hold in (bench/ and tests/ aside)
PACKAGES = ("bus", "supervisor", "dynamics_server", "joint_controllers", "plant_sim", "deploy", "examples")
MAX_FUNCTION_LINES = 80
MAX_CLASS_LINES = 250
#: argparse tables and figure drawing: long by nature, one flag or one axis after another
SIZE_EXEMPT = {
    ("deploy/cli.py", "build_parser"),
    ("supervisor/report.py", "write_figures"),
}


def test_no_function_over_80_lines_no_class_over_250():
    """Each function (docstring included) ≤ 80 lines and each class ≤ 250 in the packages, but
    the argparse tables and figure drawing named in SIZE_EXEMPT."""
    import ast

    too_long = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            where = str(path.relative_to(ROOT))
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    continue
                assert node.end_lineno is not None
                lines = node.end_lineno - node.lineno + 1
                limit = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
                if lines > limit and (where, node.name) not in SIZE_EXEMPT:
                    too_long.append(f"{where}:{node.lineno} {node.name}: {lines} lines (limit {limit})")
    assert not too_long, "\n".join(too_long)
