"""The doctor's checks of the PC and the needle's paperwork: the FBG calibration (there, how
old, made for this needle), real time (SCHED_FIFO, the memory lock, the kernel's preemption
model, the CPU governor, isolated cores: warnings, where a lab could still run) and the disk
where the runs go."""

from __future__ import annotations

import contextlib
import os
import platform
import resource
from datetime import UTC, datetime
from pathlib import Path

from hilctl.config import HilctlConfig
from hilctl.experiments.session.disk import free_bytes
from hilctl.service.doctor.checks import Check

#: Capability bits (linux/capability.h) in /proc/self/status's CapEff.
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23
CPU = Path("/sys/devices/system/cpu")


def host_checks(cfg: HilctlConfig) -> list[Check]:
    return [_calibration(cfg), *_realtime(), _disk(cfg)]


def _calibration(cfg: HilctlConfig) -> Check:
    f = cfg.fbg
    name = "FBG calibration"
    if not f.calibrated_utc:
        fix = "hilctl fbg calibrate REST_FRAMES --config C --needle-id ID; paste its [fbg]"
        return Check(name, False, "none: the nominal λ0 of [fbg]", fix, required=False)
    try:
        made = datetime.fromisoformat(f.calibrated_utc)
    except ValueError:
        return Check(
            name,
            False,
            f"fbg.calibrated_utc {f.calibrated_utc!r} is no ISO time",
            "paste the [fbg] that hilctl fbg calibrate printed",
        )
    age_days = (datetime.now(UTC) - made.astimezone(UTC)).total_seconds() / 86400
    made_for = f.calibration_needle_id or "(no needle id)"
    detail = f"made {age_days:.0f} days ago for needle {made_for}; mounted: {f.needle_id or '?'}"
    if f.needle_id and f.calibration_needle_id and f.needle_id != f.calibration_needle_id:
        return Check(
            name,
            False,
            detail,
            f"calibrate this needle (hilctl fbg calibrate --needle-id {f.needle_id})",
        )
    return Check(name, True, detail)


def _capabilities() -> int:
    with contextlib.suppress(OSError), open("/proc/self/status", encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("CapEff:"):
                return int(line.split()[1], 16)
    return 0


def _realtime() -> list[Check]:
    caps = _capabilities()
    fifo, why = True, ""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, before[0], before[1])
    except (PermissionError, OSError) as err:
        fifo, why = False, err.strerror or str(err)
    rtprio = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    memlock = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    can_lock = memlock == resource.RLIM_INFINITY or bool(caps >> CAP_IPC_LOCK & 1)
    kernel = platform.uname().version
    rt = Path("/sys/kernel/realtime").exists() or "PREEMPT_RT" in kernel
    model = (
        "PREEMPT_RT"
        if rt
        else next((m for m in ("PREEMPT_DYNAMIC", "PREEMPT") if m in kernel), "not preemptible")
    )
    governors = sorted(
        {
            p.read_text(encoding="utf-8").strip()
            for p in CPU.glob("cpu[0-9]*/cpufreq/scaling_governor")
        }
    )
    isolated = (
        (CPU / "isolated").read_text(encoding="utf-8").strip()
        if (CPU / "isolated").exists()
        else ""
    )
    return [
        Check(
            "SCHED_FIFO",
            fifo,
            "possible"
            if fifo
            else f"refused ({why}); RLIMIT_RTPRIO "
            f"{rtprio}, CAP_SYS_NICE {'yes' if caps >> CAP_SYS_NICE & 1 else 'no'}",
            "run the service as its unit does (AmbientCapabilities=CAP_SYS_NICE) or raise "
            "rtprio in /etc/security/limits.d",
            required=False,
        ),
        Check(
            "memory lock",
            can_lock,
            "possible" if can_lock else f"RLIMIT_MEMLOCK {memlock} bytes, no CAP_IPC_LOCK",
            "AmbientCapabilities=CAP_IPC_LOCK (the unit), or memlock unlimited in limits.d",
            required=False,
        ),
        Check(
            "kernel preemption",
            rt,
            f"{model} ({platform.release()})",
            "a PREEMPT_RT kernel (Debian: linux-image-rt-amd64) for 1 kHz without misses",
            required=False,
        ),
        Check(
            "CPU governor",
            not governors or governors == ["performance"],
            ", ".join(governors) if governors else "the OS exposes none (a VM?)",
            "cpupower frequency-set -g performance",
            required=False,
        ),
        Check(
            "isolated cores",
            bool(isolated),
            isolated or "none",
            "isolcpus= (or a cpuset) for the loop's core",
            required=False,
        ),
    ]


def _disk(cfg: HilctlConfig) -> Check:
    where = Path(cfg.daemon.out_dir)
    free_mb = free_bytes(where) / 2**20
    need = cfg.output.min_free_mb
    return Check(
        "disk",
        free_mb >= need,
        f"{free_mb:.0f} MB free at {where} ([output] min_free_mb {need:g})",
        f"make room under {where}",
    )
