"""The ``hilctl`` command line (spec §7).

Every command that takes ``--json`` prints one JSON object on stdout with units in the key
names; without it, a table for people. A user's mistake (a bad config, a missing file) is one
line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from hilctl import __version__
from hilctl.cli.bench import cmd_bench
from hilctl.cli.common import EXIT_INTERRUPTED, EXIT_USAGE
from hilctl.cli.doctor import cmd_doctor
from hilctl.cli.drive import cmd_drive_identify
from hilctl.cli.fbg import cmd_fbg
from hilctl.cli.model import cmd_config_show, cmd_model_insert, cmd_plan
from hilctl.cli.oracle import cmd_oracle
from hilctl.cli.service import cmd_daemon, cmd_fault_reset, cmd_session_client
from hilctl.cli.simulation import cmd_report, cmd_session_run, cmd_simulate
from hilctl.cli.study import cmd_study_run
from hilctl.config import CONTROLLER_NAMES
from hilctl.errors import DiskFullError, HilctlError, RunFailed, SessionInterrupted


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
    q.add_argument(
        "--recording",
        action="store_true",
        help="also hilctl's run recorded to run.mcap (a fourth run), and the difference",
    )
    q = bench("lockstep", "wall time of whole lockstep insertions")
    q.add_argument("--runs", type=int, default=5, help="timed insertions (default 5)")
    q.add_argument("--controller", choices=CONTROLLER_NAMES, default="rl-apid")
    q.add_argument(
        "--recording",
        action="store_true",
        help="also each insertion recorded to run.mcap, alternating, and the cost",
    )
    q.add_argument(
        "--against",
        metavar="REV",
        help="pair each insertion with one on another revision (git) of hilctl: the ratio",
    )
    q = bench("soak", "the daemon beside firmware_sim, real-time sessions back to back")
    q.add_argument("--minutes", type=float, default=20.0, help="how long (default 20)")
    q = bench("oracle", "wall time of the oracle against lockstep insertions, paired")
    q.add_argument("--runs", type=int, default=3, help="pairs (default 3)")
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
    p.add_argument("--strategy", choices=("replan", "paper"), help="default: [loop] strategy")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "oracle", help="the best final tip reachable on the scenario's true plant (one seed)"
    )
    p.add_argument("config", metavar="CONFIG")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("study", help="Monte-Carlo studies over virtual patients, on Dask")
    tsub = p.add_subparsers(dest="study_command", required=True, metavar="ACTION")
    q = tsub.add_parser("run", help="run a study file: patients × arms, then report")
    q.add_argument("study", metavar="STUDY.toml")
    q.add_argument("--out", help="output directory (default: runs/ beside the study file)")
    where = q.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="local workers (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="an existing dask scheduler")
    q.add_argument("--resume", metavar="DIR", help="continue a study from its finished runs")
    q.add_argument("--json", action="store_true", help="summary.json on stdout")
    q.set_defaults(func=cmd_study_run)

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
        if action == "status":
            q.add_argument(
                "--follow", action="store_true", help="a live panel, 10 times a second (Ctrl-C)"
            )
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

    p = sub.add_parser("doctor", help="check the rig before a needle moves: bus, end effector, "
                       "demodulator, calibration, real time, disk")  # fmt: skip
    p.add_argument("--config", metavar="CONFIG", help="the rig's config (default: /etc/hilctl)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_doctor)

    p = sub.add_parser("drive", help="the corrective-force drive: identify")
    dsub = p.add_subparsers(dest="drive_command", required=True, metavar="ACTION")
    q = dsub.add_parser("identify", help="measure the drive through the daemon; the [drive] "
                        "override and the gains it implies")  # fmt: skip
    q.add_argument("--config", metavar="CONFIG", help="the rig's config (default: /etc/hilctl)")
    q.add_argument("--socket", help="the daemon's socket (default: the config's)")
    q.add_argument("--out", metavar="FILE", help="write the [drive] override here")
    q.add_argument("--json", action="store_true", help="one JSON object on stdout")
    q.set_defaults(func=cmd_drive_identify)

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
    q.add_argument("--needle-id", default="", help="the needle calibrated (else [fbg] needle_id)")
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
    except (DiskFullError, RunFailed) as err:  # it ran (or found no room) and failed
        print(f"hilctl: error: {err}", file=sys.stderr)
        return 1
    except HilctlError as err:
        print(f"hilctl: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
