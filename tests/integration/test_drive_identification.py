"""The drive identification as a session (``kind = "drive-identify"``) in lockstep against
firmware_sim with its drive off the config: the goal's accuracy, the force window held, the
report; a drive that does not answer or saturates is one line and gives no values; a
session file that mixes the kinds is refused."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from hilctl.errors import ConfigError
from hilctl.experiments.session import run_session

ROOT = Path(__file__).resolve().parents[2]
NOMINAL = ROOT / "config" / "scenarios" / "nominal.toml"


def _session(tmp_path: Path, plant: str, extra: str = "") -> Path:
    """A drive-identify session on the nominal scenario with ``plant`` as its [plant]."""
    scenario = tmp_path / "scenario.toml"
    text = NOMINAL.read_text(encoding="utf-8")
    scenario.write_text(
        re.sub(r"^\[plant\].*$", lambda m: f"{m.group(0)}\n{plant}", text, count=1, flags=re.M),
        encoding="utf-8",
    )
    session = tmp_path / "identify.toml"
    session.write_text(
        f'[session]\nname = "identify"\nkind = "drive-identify"\nconfig = "scenario.toml"\n{extra}',
        encoding="utf-8",
    )
    return session


def _identification(root: Path) -> dict[str, object]:
    meta = json.loads((root / "drive-identify" / "meta.json").read_text(encoding="utf-8"))
    return meta["result"]["drive_identification"]


def test_the_drive_off_the_config_is_identified_within_the_goal(tmp_path: Path) -> None:
    """The drive 30 % slower, with 50 % more dead time and a 30 % softer contact than the
    config says, the load cell noisy (0.02 N): time constant and contact stiffness within
    5 %, dead time within 0.5 ms, the force inside its window, a report with the override."""
    plant = "drive_time_constant_factor = 1.3\ndrive_dead_time_factor = 1.5\n"
    plant += "contact_stiffness_factor = 0.7\n"
    root = run_session(_session(tmp_path, plant), tmp_path / "runs")
    ident = _identification(root)
    assert ident["ok"], ident["failure"]
    assert ident["time_constant_ms"] == pytest.approx(26.0, rel=0.05)
    assert ident["dead_time_ms"] == pytest.approx(3.0, abs=0.5)
    assert ident["contact_stiffness_n_per_mm"] == pytest.approx(3.5, rel=0.05)
    for key in ("time_constant_ms", "dead_time_ms", "contact_stiffness_n_per_mm",
                "load_cell_offset_n"):  # fmt: skip
        assert 0 < ident[f"{key}_sd"] < 0.05 * abs(ident[key]) + 0.01, key
    assert 0.5 < ident["force_n_max"] <= 1.5  # used, and never beyond the window
    gains = ident["gains"]
    assert gains["identified"]["pid"]["k_p"] != gains["current"]["pid"]["k_p"]
    report = (root / "report.md").read_text(encoding="utf-8")
    assert "[drive]" in report and "time_constant_ms = " in report
    assert (root / "drive_identification.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("plant", "said"),
    [
        ("contact_stiffness_factor = 0.001\n", "the drive did not respond"),
        ("drive_force_limit_n = 0.8\n", "saturates"),
    ],
)
def test_a_drive_that_does_not_answer_or_saturates_is_not_identified(
    tmp_path: Path, plant: str, said: str
) -> None:
    root = run_session(_session(tmp_path, plant), tmp_path / "runs")
    ident = _identification(root)
    assert not ident["ok"]
    assert said in str(ident["failure"]) and "\n" not in str(ident["failure"])
    assert "time_constant_ms" not in ident and "drive_override" not in ident
    assert "Not identified" in (root / "report.md").read_text(encoding="utf-8")


def test_a_session_file_that_mixes_the_kinds_is_refused(tmp_path: Path) -> None:
    groups = '[[groups]]\nname = "RL"\ncontroller = "rl-apid"\n'
    with pytest.raises(ConfigError, match="a drive-identify session has none"):
        run_session(_session(tmp_path, "", groups), tmp_path / "runs")
    (tmp_path / "insertions.toml").write_text('[session]\nname = "x"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"groups: at least one \[\[groups\]\]"):
        run_session(tmp_path / "insertions.toml", tmp_path / "runs")
