"""The ``hilctl`` command line (spec §7).

Every command that takes ``--json`` prints one JSON object on stdout with units in the key
names; without it, a table for people. A user's mistake (a bad config, a missing file) is one
line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hilctl import __version__
from hilctl.config import CONTROLLER_NAMES
from hilctl.errors import HilctlError, SessionInterrupted

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # SIGINT or SIGTERM: stopped safely, what was recorded is kept


def _print_json(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, allow_nan=False) + "\n")


def _table(title: str, columns: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for c in columns:
        table.add_column(c, justify="right")
    for r in rows:
        table.add_row(*(f"{v + 0.0:.3f}" if isinstance(v, float) else str(v) for v in r))
    Console().print(table)


def _every(depths: Sequence[float], spacing_mm: float = 10.0) -> list[int]:
    """Indices of the depths closest to multiples of ``spacing_mm`` (for readable tables)."""
    picks: list[int] = []
    target = spacing_mm
    for i, d in enumerate(depths):
        if d + 1e-9 >= target:
            picks.append(i)
            target += spacing_mm
    if depths and (not picks or picks[-1] != len(depths) - 1):
        picks.append(len(depths) - 1)
    return picks


# ------------------------------------------------------------------------------- commands
def cmd_plan(args: argparse.Namespace) -> int:
    from hilctl.config import load_config
    from hilctl.core.needle import ForceProfile, RitzModel, insert
    from hilctl.core.planner import make_plan

    cfg = load_config(args.config)
    model = RitzModel(cfg.needle_params())
    plan = make_plan(
        model,
        cfg.insertion.depth_mm,
        cfg.model.step_mm,
        cfg.plan.max_force_n,
        cfg.plan.force_stop_depth_mm,
        cfg.plan.desired_offset_mm,
    )
    free = insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, ForceProfile())
    out = {
        "force_n": plan.force_n,
        "start_depth_mm": plan.start_depth_mm,
        "stop_depth_mm": plan.stop_depth_mm,
        "cost_mm3": plan.cost_mm3,
        "depth_mm": plan.depth_mm.tolist(),
        "tip_deflection_mm": plan.tip_deflection_mm.tolist(),
        "tip_deflection_final_mm": float(plan.tip_deflection_mm[-1]),
        "uncorrected_tip_deflection_final_mm": float(free.tip_deflection_mm[-1]),
        "evaluations": plan.evaluations,
    }
    if args.json:
        _print_json(out)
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
    idx = _every(plan.depth_mm.tolist())
    _table(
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
    from hilctl.config import load_config
    from hilctl.core.needle import RitzModel, insert

    cfg = load_config(args.config)
    model = RitzModel(cfg.needle_params())
    ins = insert(model, cfg.insertion.depth_mm, cfg.model.step_mm, cfg.force_profile_value())
    out = {
        "depth_mm": ins.depth_mm.tolist(),
        "tip_deflection_mm": ins.tip_deflection_mm.tolist(),
        "force_n": ins.force_n.tolist(),
    }
    if args.json:
        _print_json(out)
        return 0
    idx = _every(ins.depth_mm.tolist())
    _table(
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
    import tomli_w

    from hilctl.config import load_config

    data = load_config(args.config).model_dump(mode="json")
    if args.json:
        _print_json(data)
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


def cmd_bench(args: argparse.Namespace) -> int:
    from hilctl import bench
    from hilctl.config import HilctlConfig, load_config

    cfg = load_config(args.config) if args.config else HilctlConfig()
    if args.bench_command == "model":
        out = bench.bench_model(cfg, solves=args.solves)
    elif args.bench_command == "fbg":
        out = bench.bench_fbg(cfg, frames=args.frames)
    elif args.bench_command == "realtime":
        out = bench.bench_realtime(cfg, seconds=args.seconds)
    elif args.bench_command == "lockstep":
        out = bench.bench_lockstep(cfg, runs=args.runs, controller=args.controller)
    else:
        out = bench.bench_controller(cfg, cycles=args.cycles)
    if args.json:
        _print_json(out)
        return 0
    _table(f"bench {args.bench_command}", ["figure", "value"], list(out.items()))
    return 0


def cmd_fbg(args: argparse.Namespace) -> int:
    from hilctl import fbg_tools
    from hilctl.config import load_config

    cfg = load_config(args.config)
    if args.fbg_command == "decode":
        out = fbg_tools.decode_file(cfg, args.frames, args.depth_mm, args.force_n)
    elif args.fbg_command == "record":
        out = fbg_tools.record(cfg, args.seconds, args.out)
    else:
        curved = [(p, float(kx), float(ky)) for p, kx, ky in (args.curved or [])]
        out = fbg_tools.calibrate(cfg, args.frames, curved)
    if args.json:
        _print_json(out)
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
        print("[fbg]\ncenter_wavelengths_nm = [")
        for row in out["center_wavelengths_nm"]:
            print("  [" + ", ".join(f"{v:.6f}" for v in row) + "],")
        print("]")
        if "calibration_per_mm" in out:
            print(f"calibration_per_mm = {json.dumps(out['calibration_per_mm'])}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from hilctl.config import load_config
    from hilctl.simulate import simulate

    cfg = load_config(args.config)
    out = simulate(cfg, args.controller, args.seed)
    if args.json:
        _print_json(
            {
                k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in out.items()
            }
        )
        return 0 if not out["faults"] else 1
    seeds = ", ".join(f"{e:.2f}" for e in out["seed_errors_mm"])
    print(
        f"{out['controller']}, seed {out['seed']}: {out['cycles']} cycles, final depth "
        f"{out['depth_final_mm']:.2f} mm, state {out['state']} ({out['wall_s']:.1f} s)"
    )
    print(
        f"true tip at the end {out['tip_deflection_final_mm']:+.3f} mm; estimate RMS error "
        f"{out['tip_estimate_rms_error_mm']:.3f} mm; tracking RMS against the plan "
        f"{out['tip_tracking_rms_mm']:.3f} mm"
    )
    print(f"seed errors (mm): {seeds or 'none placed'}")
    print(
        f"force: overshoot {out['force_overshoot_pct']:.1f} %, tracking RMS "
        f"{out['force_tracking_rms_n']:.3f} N, command total variation "
        f"{out['command_total_variation']:.1f} mm"
    )
    if out["faults"]:
        print("faults: " + "; ".join(out["faults"]))
        return 1
    return 0


def cmd_session_run(args: argparse.Namespace) -> int:
    from hilctl.session import run_session

    if sys.stderr.isatty():
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task("session", total=None)

            def progress(label: str, done: int, total: int) -> None:
                bar.update(task, description=label, completed=done, total=total)

            root = run_session(args.session, args.out, progress, args.jobs)
    else:

        def progress(label: str, done: int, total: int) -> None:
            print(f"[{done}/{total}] {label}", file=sys.stderr, flush=True)

        root = run_session(args.session, args.out, progress, args.jobs)
    print(f"session written to {root}; report: {root / 'report.md'}")
    return 0


def _socket_path(args: argparse.Namespace) -> str:
    if args.socket:
        return str(args.socket)
    from hilctl.config import DaemonConfig, load_config

    if args.config:
        return load_config(args.config).daemon.socket_path
    return DaemonConfig().socket_path


def cmd_session_client(args: argparse.Namespace) -> int:
    """``session submit|status|abort``: one request to the daemon's socket."""
    import os

    from hilctl.control_socket import request

    if args.session_command == "submit":
        req = {"cmd": "submit", "session": os.path.abspath(args.session)}
        if args.out:
            req["out"] = os.path.abspath(args.out)
    else:
        req = {"cmd": args.session_command}
    reply = request(_socket_path(args), req)
    if args.json or args.session_command == "status":
        _print_json(reply)
    elif reply.get("ok"):
        print(f"{args.session_command}: ok" + (f", {reply['dir']}" if "dir" in reply else ""))
    if not reply.get("ok"):
        print(f"hilctl: error: {reply.get('error', 'refused')}", file=sys.stderr)
        return 1
    return 0


def cmd_fault_reset(args: argparse.Namespace) -> int:
    """``fault-reset``: ask the daemon to clear the end effector's latched faults, then wait
    (up to 3 s) until the end effector reports none."""
    import time

    from hilctl.control_socket import request

    sock = _socket_path(args)
    reply = request(sock, {"cmd": "fault_reset"})
    if not reply.get("ok"):
        print(f"hilctl: error: {reply.get('error', 'refused')}", file=sys.stderr)
        return 1
    was = reply.get("latched_faults") or []
    end = time.monotonic() + 3.0
    latched: list[str] = list(was)
    while time.monotonic() < end:
        ee = request(sock, {"cmd": "status"}).get("end_effector") or {}
        latched = list(ee.get("latched_faults") or [])
        if ee.get("seen") and not latched:
            break
        time.sleep(0.1)
    out = {"ok": not latched, "cleared": was, "latched_faults": latched}
    if args.json:
        _print_json(out)
    elif latched:
        print(
            f"hilctl: error: still latched after the reset: {', '.join(latched)}", file=sys.stderr
        )
    else:
        print(
            "fault reset: the end effector reports no latched faults"
            + (f" (cleared {', '.join(was)})" if was else "")
        )
    return 0 if not latched else 1


def cmd_daemon(args: argparse.Namespace) -> int:
    from hilctl import logs
    from hilctl.daemon import Daemon

    logs.configure()
    return Daemon(args.config).serve()


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hilctl.report import write_report

    path = Path(args.dir)
    if not path.is_dir():
        from hilctl.errors import HilctlError

        raise HilctlError(f"{path}: not a directory")
    print(f"report: {write_report(path)}")
    return 0


# ------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hilctl",
        description="Hardware-in-the-loop control of corrective-force needle "
        "steering (FBG tip sensing, reverse needle model, RL-APID).",
    )
    parser.add_argument("--version", action="version", version=f"hilctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("plan", help="preoperative plan (F_lc, d_l1, d_l2, R, planned path)")
    p.add_argument("config", metavar="CONFIG")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("model", help="the Ritz needle model")
    msub = p.add_subparsers(dest="model_command", required=True, metavar="ACTION")
    q = msub.add_parser("insert", help="quasi-static insertion with [force_profile]")
    q.add_argument("config", metavar="CONFIG")
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_model_insert)

    p = sub.add_parser("config", help="configuration files")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    q = csub.add_parser("show", help="the resolved config, with every default, as TOML")
    q.add_argument("config", metavar="CONFIG")
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_config_show)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    bsub = p.add_subparsers(dest="bench_command", required=True, metavar="WHAT")

    def bench(name: str, text: str) -> argparse.ArgumentParser:
        q = bsub.add_parser(name, help=text)
        q.add_argument("--config", metavar="CONFIG", help="config file (default: nominal values)")
        q.add_argument("--json", action="store_true", help="one JSON object on stdout")
        q.set_defaults(func=cmd_bench)
        return q

    q = bench("model", "reverse-solve latency and insertion time")
    q.add_argument("--solves", type=int, default=20_000, help="timed solves (default 20000)")
    q = bench("fbg", "throughput of fbg decode (frames/s)")
    q.add_argument("--frames", type=int, default=20_000, help="frames decoded (default 20000)")
    q = bench("realtime", "1 kHz loop against firmware_sim: latency, misses")
    q.add_argument("--seconds", type=float, default=60.0, help="length of each run (default 60)")
    q = bench("lockstep", "wall time of whole lockstep insertions")
    q.add_argument("--runs", type=int, default=5, help="timed insertions (default 5)")
    q.add_argument("--controller", choices=CONTROLLER_NAMES, default="rl-apid")
    q = bench("controller", "per-cycle update cost of PID and RL-APID")
    q.add_argument("--cycles", type=int, default=100_000, help="timed cycles (default 100000)")

    p = sub.add_parser("simulate", help="one closed-loop insertion against firmware_sim")
    p.add_argument("config", metavar="CONFIG")
    p.add_argument(
        "--controller",
        choices=CONTROLLER_NAMES,
        help="default: [controller] name",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("session", help="experiment sessions")
    ssub = p.add_subparsers(dest="session_command", required=True, metavar="ACTION")
    q = ssub.add_parser("run", help="run a session file (groups × repetitions), then report")
    q.add_argument("session", metavar="SESSION.toml")
    q.add_argument("--out", default="runs", help="output directory (default: runs)")
    q.add_argument(
        "--jobs", type=int, help="lockstep runs at a time (default: one per core, at most 2)"
    )
    q.set_defaults(func=cmd_session_run)
    for action, text in (
        ("submit", "hand a session file to the running daemon"),
        ("status", "the daemon's state and its current session"),
        ("abort", "stop the daemon's running session safely"),
    ):
        q = ssub.add_parser(action, help=text)
        if action == "submit":
            q.add_argument("session", metavar="SESSION.toml")
            q.add_argument("--out", help="output directory (default: [daemon] out_dir)")
        q.add_argument("--socket", help="the daemon's socket (default: from --config)")
        q.add_argument("--config", metavar="CONFIG", help="the daemon's config file")
        q.add_argument("--json", action="store_true", help="print the daemon's JSON reply")
        q.set_defaults(func=cmd_session_client)

    p = sub.add_parser(
        "fault-reset",
        help="clear the end effector's latched faults (e-stop, timeouts) through the daemon",
    )
    p.add_argument("--socket", help="the daemon's socket (default: from --config)")
    p.add_argument("--config", metavar="CONFIG", help="the daemon's config file")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_fault_reset)

    p = sub.add_parser("daemon", help="the service: sessions over a UNIX socket, sd_notify")
    p.add_argument("--config", required=True, metavar="CONFIG")
    p.set_defaults(func=cmd_daemon)

    p = sub.add_parser("report", help="report.md, plots and summary.json for a session")
    p.add_argument("dir", metavar="RUN_DIR_OR_SESSION_DIR")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("fbg", help="FBG frames: decode, record, calibrate")
    fsub = p.add_subparsers(dest="fbg_command", required=True, metavar="ACTION")
    q = fsub.add_parser("decode", help="tip deflection of recorded frames at one depth")
    q.add_argument("frames", metavar="FRAMES", help="recorded serial frames")
    q.add_argument("--config", required=True, metavar="CONFIG")
    q.add_argument("--depth-mm", type=float, required=True, help="insertion depth (mm)")
    q.add_argument("--force-n", type=float, default=0.0, help="corrective force (N)")
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_fbg)
    q = fsub.add_parser("record", help="record frames from the configured demodulator")
    q.add_argument("out", metavar="OUT")
    q.add_argument("--config", required=True, metavar="CONFIG")
    q.add_argument("--seconds", type=float, required=True)
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_fbg)
    q = fsub.add_parser("calibrate", help="λ0 from frames at rest (+ a matrix from curved sets)")
    q.add_argument("frames", metavar="REST_FRAMES")
    q.add_argument("--config", required=True, metavar="CONFIG")
    q.add_argument(
        "--curved",
        nargs=3,
        action="append",
        metavar=("FRAMES", "KX", "KY"),
        help="frames at a known curvature (1/mm), repeatable",
    )
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_fbg)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (KeyboardInterrupt, SessionInterrupted):
        print("hilctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except HilctlError as err:
        print(f"hilctl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
