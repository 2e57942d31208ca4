"""``hilctl fbg decode|record|calibrate``: the FBG needle's frames, offline and recorded."""

from __future__ import annotations

import argparse
import json

import numpy as np

from hilctl.cli.common import load_scenario, print_json


def cmd_fbg(args: argparse.Namespace) -> int:
    from hilctl.experiments import fbg_tools  # lazy: loaded when the command runs

    cfg = load_scenario(args.config)
    if args.fbg_command == "decode":
        out = fbg_tools.decode_file(cfg, args.frames, args.depth_mm, args.force_n)
    elif args.fbg_command == "record":
        out = fbg_tools.record(cfg, args.seconds, args.out)
    else:
        curved = [(p, float(kx), float(ky)) for p, kx, ky in (args.curved or [])]
        out = fbg_tools.calibrate(cfg, args.frames, curved, args.needle_id)
    if args.json:
        print_json(out)
        return 0
    if args.fbg_command == "decode":
        tips = out["tip_deflection_mm"]
        print(
            f"{out['frames']} frames, {out['good_frames']} good, {out['bad_frames']} bad "
            f"(CRC {out['bad_crc']}, length {out['bad_length']}, flagged "
            f"{sum(out['flagged'].values())}), {out['lost_sync']} resynchronisations"
        )
        if tips:
            a = np.asarray(tips)
            b = np.asarray(out["tip_out_of_plane_mm"])
            print(
                f"tip deflection at {args.depth_mm:g} mm: mean {a.mean():+.3f} mm "
                f"(s.d. {a.std():.3f}), out of plane {b.mean():+.3f} mm"
            )
    elif args.fbg_command == "record":
        print(
            f"recorded {out['frames']} frames to {out['out']} ({out['timeouts']} timeouts"
            + (f"; stopped: {out['device_lost']}" if out["device_lost"] else "")
            + ")"
        )
        if out["device_lost"]:
            return 1
    else:
        print("[fbg]")
        print(f'calibration_needle_id = "{out["calibration_needle_id"]}"')
        print(f'calibrated_utc = "{out["calibrated_utc"]}"')
        print("center_wavelengths_nm = [")
        for row in out["center_wavelengths_nm"]:
            print("  [" + ", ".join(f"{v:.6f}" for v in row) + "],")
        print("]")
        if "calibration_per_mm" in out:
            print(f"calibration_per_mm = {json.dumps(out['calibration_per_mm'])}")
    return 0
