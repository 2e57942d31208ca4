#!/usr/bin/env python3
"""Compare the force controllers in process (no CAN): table + Fig 15/17-style PNGs.

Usage: python tools/compare_controllers.py [--config config/nominal.toml] [--seeds 10]
       [--out runs/comparison]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hilctl.config import load_config
from hilctl.devtools.comparison import compare, table_markdown
from hilctl.errors import HilctlError


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="config/nominal.toml")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("runs/comparison"))
    args = ap.parse_args()
    try:
        cfg = load_config(args.config)
    except HilctlError as err:
        print(f"compare_controllers: error: {err}", file=sys.stderr)
        return 2
    result = compare(cfg, seeds=args.seeds, out_dir=args.out)
    sys.stdout.write(table_markdown(result))
    print(
        f"wrote {args.out}/comparison.md, comparison.json, fig15_force_tracking.png, "
        "fig17_gain_adaptation.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
