"""Build the plant as an FMI 2.0 Co-Simulation FMU (``ffsm fmu build``), with pythonfmu.

The slave is :mod:`plant.fmu_slave`. An FMU built with pythonfmu runs inside the host's
Python interpreter, so its modules must not clash with the host's: the builder copies
the slave and the plant modules it needs under names that carry a hash of their sources
(``_ffsm_fmu_plant_<hash>``, ``_ffsm_fmu_slave_<hash>``), rewriting their ``plant.``
imports. A host that has ``plant`` imported (ffsm itself) and the FMU thus never share a
module, and two FMUs built from different sources never share one either.

pythonfmu is imported lazily, only by :func:`build_fmu`.
"""

from __future__ import annotations

import hashlib
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

_HERE = Path(__file__).parent
BUNDLED_MODULES = ("params", "kernels", "kinematics", "dynamics", "collision", "barrier", "potential", "controllers",
                   "observation")
"""Plant modules copied into the FMU (what :mod:`plant.fmu_slave` imports, transitively)."""
MODEL_NAME = "SpaceManipulator"
JOINTS = tuple(range(2, 9))
XYZ = ("x", "y", "z")


def input_names() -> list[str]:
    """Input variables, in the order of the joint-rate vector: ``qdot_2`` .. ``qdot_8``."""
    return [f"qdot_{j}" for j in JOINTS]


def state_output_names() -> list[str]:
    """Outputs that make up the plant state: base position (3), quaternion wxyz (4), joint angles (7)."""
    return ([f"base_position_{a}" for a in XYZ] + [f"base_quaternion_{a}" for a in "wxyz"]
            + [f"joint_angle_{j}" for j in JOINTS])


def task_output_names() -> list[str]:
    """Outputs of the task: end-effector position (3) and pointing (3), ``d_et``, ``a_et``, ``d_min``."""
    return [f"ee_position_{a}" for a in XYZ] + [f"ee_direction_{a}" for a in XYZ] + ["d_et", "a_et", "d_min"]


def parameter_values(joint_angles: np.ndarray, base_position: np.ndarray, target_position: tuple[float, ...],
                     target_direction: tuple[float, ...]) -> dict[str, float]:
    """Parameter name -> value for one run (``joint_angles`` (7,) rad, the rest (3,))."""
    out = {f"phi0_{j}": float(v) for j, v in zip(JOINTS, joint_angles, strict=True)}
    out.update({f"base0_{a}": float(v) for a, v in zip(XYZ, base_position, strict=True)})
    out.update({f"target_p{a}": float(v) for a, v in zip(XYZ, target_position, strict=True)})
    out.update({f"target_d{a}": float(v) for a, v in zip(XYZ, target_direction, strict=True)})
    return out


def _sources() -> dict[str, str]:
    files = {m: (_HERE / f"{m}.py").read_text() for m in BUNDLED_MODULES}
    files["fmu_slave"] = (_HERE / "fmu_slave.py").read_text()
    return files


def source_tag() -> str:
    """Short hash of the bundled sources: the suffix of the FMU's module names."""
    h = hashlib.sha256()
    for name, text in sorted(_sources().items()):
        h.update(name.encode() + b"\0" + text.encode() + b"\0")
    return h.hexdigest()[:12]


def _rewrite(text: str, package: str) -> str:
    text = re.sub(r"\bfrom\s+plant\s+import\b", f"from {package} import", text)
    return re.sub(r"\b(from|import)\s+plant\.", rf"\1 {package}.", text)


def build_fmu(out: str | Path) -> Path:
    """Build the FMU; ``out`` is a ``.fmu`` file name or a folder (then ``SpaceManipulator.fmu`` in it).

    Returns the path of the FMU.
    """
    from pythonfmu.builder import FmuBuilder

    out = Path(out)
    dest = out if out.suffix == ".fmu" else out / f"{MODEL_NAME}.fmu"
    dest.parent.mkdir(parents=True, exist_ok=True)
    tag = source_tag()
    package, slave_module = f"_ffsm_fmu_plant_{tag}", f"_ffsm_fmu_slave_{tag}"
    sources = _sources()
    with tempfile.TemporaryDirectory(prefix="ffsm_fmu_build_") as tmp:
        stage = Path(tmp)
        pkg = stage / package
        pkg.mkdir()
        (pkg / "__init__.py").write_text('"""The ffsm plant, bundled inside an FMU under a name of its own."""\n')
        for m in BUNDLED_MODULES:
            (pkg / f"{m}.py").write_text(_rewrite(sources[m], package))
        script = stage / f"{slave_module}.py"
        script.write_text(_rewrite(sources["fmu_slave"], package))
        before = set(sys.modules)
        try:
            FmuBuilder.build_FMU(script, dest, project_files=[pkg])
        finally:
            # The builder imported the staged copies; drop them so that the FMU loads its own.
            for name in set(sys.modules) - before:
                if name == package or name.startswith(package + ".") or name == slave_module:
                    del sys.modules[name]
            while str(stage) in sys.path:
                sys.path.remove(str(stage))
    return dest
