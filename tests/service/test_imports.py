"""Importing the service never pulls torch, training or gymnasium (STYLE.md boundaries)."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["service", "service.app", "service.cli", "service.settings"])
def test_service_import_leaves_forbidden_modules_out(module: str) -> None:
    code = (f"import sys, {module}\n"
            "if '{module}' == 'service.app':\n"
            "    from service.app import create_app\n"
            "bad = [m for m in ('torch', 'training', 'gymnasium') if m in sys.modules]\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code.replace("{module}", module)], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "", f"importing {module} imported {out.stdout.strip()}"


def test_ffsm_cli_serve_help_does_not_import_torch() -> None:
    code = ("import sys\nfrom service.cli import register\nimport argparse\np = argparse.ArgumentParser()\n"
            "register(p.add_subparsers())\nprint('torch' in sys.modules, 'fastapi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]  # heavy imports stay inside the handler
