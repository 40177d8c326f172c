"""``ffsm urdf``, ``ffsm mjcf`` and ``ffsm fmu build`` (heavy imports inside the handlers)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ffsm.args import CommandError, positive_float, writable_file, writable_folder
from plant.params import JOINT_RATE_LIMIT


def _urdf(args: argparse.Namespace) -> int:
    from plant.urdf import write_urdf

    print(f"wrote {write_urdf(args.out, qdot_max=args.qdot_max)}")
    return 0


def _mjcf(args: argparse.Namespace) -> int:
    from plant.mjcf import write_mjcf

    print(f"wrote {write_mjcf(args.out, qdot_max=args.qdot_max)}")
    return 0


def _fmu_out(text: str) -> str:
    """``--out`` of ``ffsm fmu build``: a ``.fmu`` file, else a folder."""
    return writable_file(text) if Path(text).suffix == ".fmu" else writable_folder(text)


def _fmu_build(args: argparse.Namespace) -> int:
    from plant.fmu import build_fmu

    try:
        import pythonfmu  # noqa: F401
    except ModuleNotFoundError:
        raise CommandError("building an FMU needs pythonfmu: install the fmu extra (pip install 'ffsm[fmu]')") from None
    print(f"wrote {build_fmu(args.out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("urdf", help="write the robot as URDF (base, 8 links, masses, inertias, joints)")
    p.add_argument("--out", type=writable_file, default="robot.urdf", help="output file (default %(default)s)")
    p.add_argument("--qdot-max", type=positive_float, default=JOINT_RATE_LIMIT,
                   help="joint velocity limit written, rad/s (> 0; default %(default)s)")
    p.set_defaults(func=_urdf)

    m = sub.add_parser("mjcf", help="write the robot as MJCF for MuJoCo (free-floating base, zero gravity, "
                                    "capsule links, velocity actuators, end-effector site, mocap target)")
    m.add_argument("--out", type=writable_file, default="robot.xml", help="output file (default %(default)s)")
    m.add_argument("--qdot-max", type=positive_float, default=JOINT_RATE_LIMIT,
                   help="actuators' joint-rate range ±, rad/s (> 0; default %(default)s)")
    m.set_defaults(func=_mjcf)

    f = sub.add_parser("fmu", help="the plant as an FMI 2.0 co-simulation FMU")
    fsub = f.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build the FMU with pythonfmu")
    b.add_argument("--out", type=_fmu_out, default="SpaceManipulator.fmu", help="output .fmu file or folder (default %(default)s)")
    b.set_defaults(func=_fmu_build)
