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


def test_lazy_package_exports_resolve():
    import transloc3d.eval as ev
    import transloc3d.models as models

    for pkg in (models, ev):
        for name in pkg.__all__:
            assert getattr(pkg, name) is not None, f"{pkg.__name__}.{name}"
    from transloc3d.models import TransLoc3D, build_model  # noqa: F401

    try:
        models.nonsense  # noqa: B018
    except AttributeError as exc:
        assert "nonsense" in str(exc)
    else:
        raise AssertionError("models.nonsense resolved")
