#!/usr/bin/env python3
"""The drive's identification on a scenario whose drive is off the config, and what it gives
back: the force overshoot of PID and RL-APID with the drive as the config says, as it is
(off the config), and as it is with the identified ``[drive]`` in the config.

The identification runs as ``hilctl drive identify`` does, in lockstep: the excitation with
the stage still against firmware_sim, then the fit. The three cases keep the same plant;
only the controller's ``[drive]`` differs (firmware_sim.scenario.with_model_drive). Seeds
0…N−1. Writes its section of docs/results.md.

Usage: python tools/drive_identification.py [--seeds 10] [--jobs 2] [--doc docs/results.md]
                                            [CONFIG]   (default: physics-moderate)
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.devtools.docs import generated_by, replace_section

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = "config/scenarios/physics-moderate.toml"
CONTROLLERS = ("pid", "rl-apid")
CASES = ("as the config says", "off the config", "off the config, identified")


def _identify(path: str) -> dict[str, Any]:
    from firmware_sim.config import load_scenario
    from hilctl.control.drive_identification import KEY, identified
    from hilctl.experiments.simulate import run_lockstep

    cfg = load_scenario(ROOT / path)[0]
    return identified(run_lockstep(cfg, "drive-excitation", 0), cfg).figures[KEY]


def _case(path: str, case: str, override: dict[str, float]) -> Any:
    from firmware_sim.config import load_scenario
    from firmware_sim.scenario import DRIVE_FACTORS, with_model_drive

    cfg = load_scenario(ROOT / path)[0]
    if case == CASES[0]:
        plant = {**cfg.plant, **dict.fromkeys(DRIVE_FACTORS, 1.0)}
        return cfg.model_copy(update={"plant": plant})
    return with_model_drive(cfg, override) if case == CASES[2] else cfg


def _run(job: tuple[str, str, dict[str, float], str, int]) -> dict[str, Any]:
    from hilctl.experiments.simulate import simulate

    path, case, override, controller, seed = job
    out = simulate(_case(path, case, override), controller, seed)
    out.update(case=case)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=DEFAULT)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "results.md")
    args = ap.parse_args()
    ident = _identify(args.config)
    if not ident["ok"]:
        print(f"drive_identification: not identified: {ident['failure']}", file=sys.stderr)
        return 1
    override = ident["drive_override"]
    jobs = [(args.config, case, override, c, s) for case in CASES for c in CONTROLLERS
            for s in range(args.seeds)]  # fmt: skip
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
    from firmware_sim.config import load_scenario
    from firmware_sim.scenario import DRIVE_FACTORS

    cfg = load_scenario(ROOT / args.config)[0]
    truth = {key: getattr(cfg.drive, key) * float(cfg.plant.get(f, 1.0))
             for f, key in DRIVE_FACTORS.items()}  # fmt: skip
    name = Path(args.config).stem
    lines = [
        "## The drive identified (`hilctl drive identify`)",
        "",
        generated_by(f"python tools/drive_identification.py --seeds {args.seeds}")
        + f" Scenario {name}: its drive is off the config ([plant] factors), the load cell "
        "noisy and 3 % high. The identification ran as `hilctl drive identify` does, in "
        "lockstep against firmware_sim (the stage still, the excitation inside its force "
        f"window of {ident['excitation']['force_window_n']:g} N: largest force "
        f"{ident['force_n_max']:.2f} N).",
        "",
        "| `[drive]` key | config | true (firmware_sim) | identified |",
        "|---|---|---|---|",
    ]
    for key in truth:
        lines.append(
            f"| `{key}` | {getattr(cfg.drive, key):g} | {truth[key]:.3g} | "
            f"{ident[key]:.3f} ± {ident[f'{key}_sd']:.2g} |"
        )
    lines += [
        "",
        "The identified contact stiffness carries the load cell's 3 % gain error: it is the "
        "gain the controller sees.",
        "",
        f"Force overshoot (%, mean ± s.d. over {args.seeds} seeds), the replan strategy: the "
        "raw peak over the reference's peak, and at the reference's jumps on the force "
        "low-passed at 20 Hz (the paper's sense, docs/design.md):",
        "",
        "| drive | " + " | ".join(f"{c}: peak | {c}: at jumps" for c in CONTROLLERS) + " |",
        "|---|" + "---|---|" * len(CONTROLLERS),
    ]
    means: dict[tuple[str, str, str], float] = {}
    figures = ("force_overshoot_pct", "force_overshoot_jump_pct")
    for case in CASES:
        cells = []
        for c in CONTROLLERS:
            for key in figures:
                v = np.array(
                    [r[key] for r in results if r["case"] == case and r["controller"] == c],
                    dtype=float,
                )
                means[case, c, key] = float(v.mean())
                cells.append(f"{v.mean():.1f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.1f}")
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    lines.append("")
    for key, what in zip(figures, ("the peak", "at the jumps"), strict=True):
        back = [c for c in CONTROLLERS if means[CASES[2], c, key] - means[CASES[0], c, key] <= 1.0]
        not_back = [c for c in CONTROLLERS if c not in back]
        lines.append(
            f"Back within 1 point of the drive the config says with the identified `[drive]`, "
            f"{what}: "
            + (", ".join(back) or "none")
            + (f"; not: {', '.join(not_back)}." if not_back else ".")
        )
    # Seed by seed (the same bevel forces and noise in both cases): the difference and its
    # standard error, so that a reader sees whether 1 point is resolved at all.
    lines += ["", "Identified minus as the config says, paired by seed (mean ± s.e.):", ""]
    for c in CONTROLLERS:
        cells = []
        for key, what in zip(figures, ("peak", "at the jumps"), strict=True):
            a, b = ({r["seed"]: r[key] for r in results if r["case"] == k and r["controller"] == c}
                    for k in (CASES[2], CASES[0]))  # fmt: skip
            d = np.array([a[s] - b[s] for s in sorted(a)], dtype=float)
            se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
            cells.append(f"{what} {d.mean():+.1f} ± {se:.1f}")
        lines.append(f"- {c}: " + ", ".join(cells) + " points")
    lines += [
        "",
        "Without the identification (the drive off the config, the config's `[drive]`) "
        "the overshoot at the jumps is "
        + ", ".join(f"{c} {means[CASES[1], c, figures[1]]:.1f} %" for c in CONTROLLERS)
        + "; RL-APID's state is scaled to the load cell's noise, not to the drive, and only "
        "its initial gains come from the `[drive]` (docs/design.md).",
    ]
    text = "\n".join(lines) + "\n"
    replace_section(args.doc, "drive-identification", text, "# Closed-loop results")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
