"""``hilctl plan``, ``model insert`` and ``config show``: the needle model and the
configs, offline."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import tomli_w

from firmware_sim.config import resolved_dump
from hilctl import __version__
from hilctl.cli.common import every, load_scenario, print_json, table


def cmd_plan(args: argparse.Namespace) -> int:
    from hilctl.core.needle import (  # lazy: loaded when the command runs
        ForceProfile,
        RitzModel,
        insert,
    )
    from hilctl.core.planner import make_plan  # lazy: loaded when the command runs

    cfg = load_scenario(args.config)
    model = RitzModel(cfg.needle_params())
    plan = make_plan(
        model,
        cfg.insertion.depth_mm,
        cfg.model.step_mm,
        cfg.plan.plan_force_limit_n,
        cfg.plan.force_stop_depth_mm,
        cfg.plan.desired_offset_mm,
    )
    free = insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, ForceProfile())
    out = {
        **plan.as_dict(),
        "tip_deflection_final_mm": float(plan.tip_deflection_mm[-1]),
        "uncorrected_tip_deflection_final_mm": float(free.tip_deflection_mm[-1]),
    }
    if args.json:
        print_json(out)
        return 0
    print(
        f"plan for {args.config}: F_lc = {plan.force_n:+.3f} N from d_l1 = "
        f"{plan.start_depth_mm:.2f} mm to d_l2 = {plan.stop_depth_mm:.2f} mm, "
        f"R = {plan.cost_mm3:.3f} mm³ ({plan.evaluations} model insertions)"
    )
    print(
        f"tip at {cfg.insertion.depth_mm:g} mm: {plan.tip_deflection_mm[-1]:+.3f} mm planned, "
        f"{free.tip_deflection_mm[-1]:+.3f} mm without correction"
    )
    idx = every(plan.depth_mm.tolist())
    table(
        "planned tip trajectory",
        ["depth (mm)", "tip (mm)", "uncorrected tip (mm)"],
        [
            (
                float(plan.depth_mm[i]),
                float(plan.tip_deflection_mm[i]),
                float(free.tip_deflection_mm[i]),
            )
            for i in idx
        ],
    )
    return 0


def cmd_model_insert(args: argparse.Namespace) -> int:
    from hilctl.core.needle import (  # lazy: loaded when the command runs
        RitzModel,
        insert,
    )

    cfg = load_scenario(args.config)
    model = RitzModel(cfg.needle_params())
    ins = insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, cfg.force_profile_value())
    out = {
        "depth_mm": ins.depth_mm.tolist(),
        "tip_deflection_mm": ins.tip_deflection_mm.tolist(),
        "force_n": ins.force_n.tolist(),
    }
    if args.json:
        print_json(out)
        return 0
    idx = every(ins.depth_mm.tolist())
    table(
        f"Ritz insertion, n = {cfg.model.n_modes}, step {cfg.model.step_mm:g} mm",
        ["depth (mm)", "tip deflection (mm)", "corrective force (N)"],
        [
            (float(ins.depth_mm[i]), float(ins.tip_deflection_mm[i]), float(ins.force_n[i]))
            for i in idx
        ],
    )
    return 0


def cmd_config_show(args: argparse.Namespace) -> int:
    """``config show FILE``: the resolved config, every default included, as TOML (JSON with
    ``--json``). Keys without a value (None) are left out: TOML has no null."""

    data = resolved_dump(load_scenario(args.config))
    if args.json:
        print_json(data)
        return 0

    def drop_none(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: drop_none(x) for k, x in v.items() if x is not None}
        return v

    sys.stdout.write(
        f"# {args.config} resolved: every key, the defaults included (hilctl {__version__})\n"
        + tomli_w.dumps(drop_none(data))
    )
    return 0
