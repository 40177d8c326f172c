"""Importing the runtime never pulls torch, training or gymnasium (STYLE.md boundaries)."""

from __future__ import annotations

import subprocess
import sys

import pytest

FORBIDDEN = ("torch", "training", "gymnasium", "fastapi")


@pytest.mark.parametrize("module", ["runtime", "runtime.controller", "runtime.policy", "runtime.safety",
                                    "runtime.estimator", "runtime.model_file", "runtime.cli"])
def test_runtime_import_leaves_forbidden_modules_out(module: str) -> None:
    code = (f"import sys, {module}; bad = [m for m in {FORBIDDEN!r} if m in sys.modules "
            f"or any(k.startswith(m + '.') for k in sys.modules)]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"importing {module} imported {out.stdout.strip()}"
