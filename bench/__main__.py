"""Run every ``bench/bench_*.py`` (or those named) and print their figures as a table.

Usage: ``python -m bench [NAME ...] [--json FILE]``. Each benchmark is a subprocess that
prints one JSON object on its last line of output.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from ffsm.tables import text_table

HERE = Path(__file__).resolve().parent


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench")
    ap.add_argument("names", nargs="*", help="benchmarks to run (default: all), e.g. plant runtime")
    ap.add_argument("--json", help="write all results to this file")
    args = ap.parse_args()
    files = sorted(HERE.glob("bench_*.py"))
    if args.names:
        files = [f for f in files if f.stem.removeprefix("bench_") in args.names]
    results, failed = {}, []
    for f in files:
        name = f.stem.removeprefix("bench_")
        print(f"running {name} ...", file=sys.stderr, flush=True)
        res = subprocess.run([sys.executable, str(f)], capture_output=True, text=True, cwd=HERE.parent)
        lines = [line for line in res.stdout.strip().splitlines() if line.strip()]
        try:
            results[name] = json.loads(lines[-1])
        except (IndexError, json.JSONDecodeError):
            failed.append(name)
            print(f"{name} failed (exit {res.returncode}):\n{res.stderr[-2000:]}", file=sys.stderr)
    rows = [(name, k, v) for name, d in results.items() for k, v in _flatten(d)]
    if rows:
        print(text_table(("bench", "figure", "value"),
                         [(name, k, f"{v:.4g}" if isinstance(v, float) else str(v)) for name, k, v in rows]))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
