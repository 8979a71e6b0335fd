"""Print the paper's Table IV (time per step), measured on a simulated control loop.

    python examples/runtime/table_iv.py [--steps 400] [--chunk 25] [--json]
"""

from __future__ import annotations

import argparse
import json

from edgec.runtime import table_iv

PAPER = {("PC", "Synchronous"): 0.066, ("X5", "Synchronous"): 0.161, ("X5", "TEDA"): 0.041}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--chunk", type=int, default=25)
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args()
    rows = table_iv(args.steps, args.chunk)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"Time per step (s), chunk size {args.chunk}, {args.steps} steps on a VirtualClock")
    print(f"{'platform':<22}{'t1':>7}{'t2':>7}{'t3':>7}{'t4':>7}{'total':>8}{'paper':>8}")
    for r in rows:
        label = f"{r['platform']} ({'TEDA' if r['scheduler'] == 'TEDA' else 'baseline'})"
        paper = PAPER[(r["platform"], r["scheduler"])]
        print(
            f"{label:<22}{r['t1']:7.3f}{r['t2']:7.3f}{r['t3']:7.3f}{r['t4']:7.3f}"
            f"{r['total']:8.3f}{paper:8.3f}"
        )


if __name__ == "__main__":
    main()
