"""``ffsm urdf`` and ``ffsm fmu build`` (heavy imports inside the handlers)."""

from __future__ import annotations

import argparse

from plant.params import JOINT_RATE_LIMIT


def _urdf(args: argparse.Namespace) -> int:
    from plant.urdf import write_urdf

    print(f"wrote {write_urdf(args.out, qdot_max=args.qdot_max)}")
    return 0


def _fmu_build(args: argparse.Namespace) -> int:
    from plant.fmu import build_fmu

    print(f"wrote {build_fmu(args.out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("urdf", help="write the robot as URDF (base, 8 links, masses, inertias, joints)")
    p.add_argument("--out", default="robot.urdf", help="output file (default %(default)s)")
    p.add_argument("--qdot-max", type=float, default=JOINT_RATE_LIMIT, help="joint velocity limit written, rad/s")
    p.set_defaults(func=_urdf)

    f = sub.add_parser("fmu", help="the plant as an FMI 2.0 co-simulation FMU")
    fsub = f.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build the FMU with pythonfmu")
    b.add_argument("--out", default="SpaceManipulator.fmu", help="output .fmu file or folder (default %(default)s)")
    b.set_defaults(func=_fmu_build)
