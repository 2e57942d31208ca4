"""``hilctl oracle``: a scenario's physical limit for one seed (hilctl.experiments.oracle)."""

from __future__ import annotations

import argparse

from hilctl.cli.common import load_scenario, print_json


def cmd_oracle(args: argparse.Namespace) -> int:
    from hilctl.experiments.oracle import find_oracle  # lazy: loaded when the command runs

    cfg = load_scenario(args.config)
    out = find_oracle(cfg, args.seed).as_dict()
    if args.json:
        print_json(out)
        return 0
    print(
        f"seed {out['seed']}: best final tip {out['final_tip_oracle_mm']:+.4f} mm "
        f"(no force: {out['final_tip_none_mm']:+.3f} mm), reduction "
        f"{out['reduction_oracle_pct']:.1f} %; path RMS {out['path_rms_oracle_mm']:.3f} mm, "
        f"force TV {out['force_reference_tv_n']:.1f} N ({out['wall_s']:.1f} s)"
    )
    for name, v in out["variants"].items():
        what = {"force_limit_1p5x": "at 1.5 × F_max", "full_depth": "force to full depth"}[name]
        print(
            f"  {what}: {v['final_tip_oracle_mm']:+.4f} mm, "
            f"reduction {v['reduction_oracle_pct']:.1f} %"
        )
    if not out["converged"]:
        print("  (the rounds did not settle: the figure is the best found)")
    return 0
