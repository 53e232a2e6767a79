"""The `transloc3d` command: version, environment info, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import transloc3d
from transloc3d import cli


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"transloc3d {transloc3d.__version__}"


def test_info_json(capsys):
    assert cli.main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    import torch

    assert info["torch"] == torch.__version__
    assert info["torch_threads"] == torch.get_num_threads()
    assert info["cuda_available"] == torch.cuda.is_available()


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "usage: transloc3d" in capsys.readouterr().out


def test_user_errors_exit_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: transloc3d\nchanels: 64\n")
    proc = subprocess.run(
        [sys.executable, "-m", "transloc3d.cli", "model-info", str(bad)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "chanels" in proc.stderr and str(bad) in proc.stderr
    assert "Traceback" not in proc.stderr


def test_help_does_not_import_torch():
    """`transloc3d --help` builds every subcommand's parser without importing torch (4.7 s of
    imports on the 2-core CI machine before models/__init__ became lazy)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from transloc3d.cli import build_parser\n"
        "build_parser().format_help()\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


LAZY_PACKAGES = (
    "transloc3d.models",
    "transloc3d.eval",
    "transloc3d.retrieval",
    "transloc3d.data.benchmark",
    "transloc3d.data.lidar",
    "transloc3d.viz",
    "transloc3d.train",
)


@pytest.mark.parametrize("package", LAZY_PACKAGES)
def test_lazy_package_exports_are_the_objects_of_their_modules(package):
    import importlib

    pkg = importlib.import_module(package)
    assert pkg.__all__ == sorted(pkg._EXPORTS) and pkg.__all__
    for name, module in pkg._EXPORTS.items():
        defined = getattr(importlib.import_module(module), name)
        assert getattr(pkg, name) is defined, f"{package}.{name}"
        if hasattr(defined, "__module__") and callable(defined):
            assert defined.__module__ == module, f"{package}.{name} is defined elsewhere"
    with pytest.raises(AttributeError, match="has no attribute 'nonsense'"):
        pkg.nonsense  # noqa: B018


PLANTED = """
from transloc3d.errors import InputError


def register(subparsers):
    p = subparsers.add_parser("boom")
    p.add_argument("kind")
    p.set_defaults(func=run)


def run(args):
    if args.kind == "input":
        raise InputError("scan.pcd: the cloud has no points")
    if args.kind == "file":
        open(args.kind + "/nowhere.bin")
    return 1 / 0  # a bug
"""


@pytest.fixture
def planted(tmp_path, monkeypatch):
    (tmp_path / "planted_command.py").write_text(PLANTED)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("planted_command",))
    return tmp_path


def test_an_input_error_is_one_line_and_a_bug_keeps_its_traceback(planted, capsys):
    assert cli.main(["boom", "input"]) == 2
    assert capsys.readouterr().err == "transloc3d boom: error: scan.pcd: the cloud has no points\n"
    assert cli.main(["boom", "file"]) == 2  # the file system's errors name their file
    assert "file/nowhere.bin" in capsys.readouterr().err
    with pytest.raises(ZeroDivisionError):
        cli.main(["boom", "bug"])
    # A ValueError from inside a library (numpy, torch) is a bug too, not an input error.
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); from transloc3d import cli\n"
        "import planted_command\n"
        "def run(args): raise ValueError('could not broadcast shapes')\n"
        "planted_command.run = run\n"
        "cli.COMMAND_MODULES = ('planted_command',)\n"
        "sys.exit(cli.main(['boom', 'x']))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(planted)], capture_output=True, text=True
    )
    assert proc.returncode == 1 and "Traceback" in proc.stderr
    assert "ValueError: could not broadcast shapes" in proc.stderr
