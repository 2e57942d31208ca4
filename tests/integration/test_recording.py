"""run.mcap, read back with the mcap package's reader (not the writer's library): the topics,
a message per cycle, every CAN frame decodable by cantools from the DBC attached to the file,
the attachments and the metadata; and what a SIGKILL leaves."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from hilctl.cli import main
from hilctl.recording import topics

TOPICS = {
    topics.CYCLE, topics.CAN_FRAMES, topics.FBG_FRAMES, topics.EVENTS, topics.SHAPE, topics.PATH,
}  # fmt: skip


def _given_as(form: str, msgs: list[can.Message]) -> Any:
    """CAN frames as a run hands them to the columns: python-can messages (a trace's), or
    taken as they passed (the lockstep buses' taps, :class:`TakenFrames`)."""
    from hilctl.recording.rings import TakenFrames

    if form == "messages":
        return msgs
    taken = TakenFrames()
    for msg in msgs:
        taken.take(msg)
    return taken


FORMS = ["messages", "taken"]


def _session(tmp_path: Path, depth_mm: float, speed_mm_s: float = 5.0, reps: int = 1) -> Path:
    (tmp_path / "scenario.toml").write_text(
        f"[insertion]\ndepth_mm = {depth_mm}\nspeed_mm_s = {speed_mm_s}\n"
        f"[seeds]\ndepths_mm = [{depth_mm / 2}, {depth_mm}]\n"
        f"[plan]\nforce_stop_depth_mm = {depth_mm - 2}\n",
        encoding="utf-8",
    )
    path = tmp_path / "session.toml"
    path.write_text(
        f'[session]\nname = "rec"\nconfig = "scenario.toml"\nrepetitions = {reps}\n'
        '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    return path


#: The field types Lichtblick's and Foxglove's JSON-schema reader takes (parseJsonSchema in
#: Lichtblick's packages/mcap-support, 1.28): one type per field; arrays of these but
#: "array". A schema outside them is refused whole: the topic cannot be plotted at all.
_READER_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _lichtblick_refuses(schema: dict[str, Any], at: str = "") -> list[str]:
    """Why Lichtblick's parseJsonSchema would refuse ``schema`` (an object's), [] if it
    would not: its rules, in its order."""
    if schema.get("type") != "object":
        return [f'{at or "root"}: expected "type": "object", got {schema.get("type")!r}']
    why = []
    for name, field in schema.get("properties", {}).items():
        where = f"{at}.{name}" if at else name
        kind = field.get("type")
        if not isinstance(kind, str) or kind not in _READER_TYPES:
            why.append(f"{where}: unsupported type {kind!r}")
        elif kind == "object":
            why += _lichtblick_refuses(field, where)
        elif kind == "array":
            item = field.get("items", {}).get("type")
            if item == "object":
                why += _lichtblick_refuses(field["items"], where)
            elif not isinstance(item, str) or item not in _READER_TYPES - {"array", "object"}:
                why.append(f"{where}: unsupported type {item!r} for array item")
    return why


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "boolean": (bool,),
    "number": (int, float),
    "integer": (int,),
    "string": (str,),
    "array": (list,),
    "object": (dict,),
}


def _conforms(message: dict[str, Any], schema: dict[str, Any]) -> list[str]:
    """What of a decoded JSON message its schema does not say: a field it does not list, a
    value of another type (null is a number's gap), a string outside its enum."""
    why = []
    for name, value in message.items():
        field = schema["properties"].get(name)
        if field is None:
            why.append(f"{name}: not in the schema")
        elif value is None and field["type"] == "number":
            continue
        elif isinstance(value, bool) != (field["type"] == "boolean") or not isinstance(
            value, _JSON_TYPES[field["type"]]
        ):  # a bool is an int to Python, not to JSON
            why.append(f"{name}: {value!r} is no {field['type']}")
        elif "enum" in field and value not in field["enum"]:
            why.append(f"{name}: {value!r} not in {field['enum']}")
    return why


def test_the_rules_of_lichtblicks_schema_reader_refuse_what_it_refuses() -> None:
    """The check below, on the three kinds of schema Lichtblick 1.28 refuses in a run.mcap
    (its alerts: "Unsupported type [...] for time_s", for signals, and "Unsupported type
    "array" for array item wavelengths_nm"), and on what it reads."""
    number_or_null = {"type": "object", "properties": {"time_s": {"type": ["number", "null"]}}}
    assert _lichtblick_refuses(number_or_null) == ["time_s: unsupported type ['number', 'null']"]
    nested = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
    assert _lichtblick_refuses({"type": "object", "properties": {"wl": nested}}) == [
        "wl: unsupported type 'array' for array item"
    ]
    fine = {
        "type": "object",
        "properties": {
            "n": {"type": "number"},
            "a": {"type": "array", "items": {"type": "integer"}},
            "o": {"type": "object", "properties": {"x": {"type": "number"}}},
            "p": {"type": "array", "items": {"type": "object", "properties": {}}},
        },
    }
    assert _lichtblick_refuses(fine) == []
    assert _lichtblick_refuses({"type": "object", "properties": {"o": {"type": "null"}}})


def _messages(path: Path, topic: str) -> list[dict[str, Any]]:
    with path.open("rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def test_a_session_run_is_recorded_in_one_mcap_file(tmp_path: Path) -> None:
    assert main(["session", "run", str(_session(tmp_path, 8.0)), "--out", str(tmp_path)]) == 0
    (run,) = tmp_path.glob("rec-*/rl-apid-01")
    meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
    assert meta["recording"] == {"file": "run.mcap", "complete": True, "note": ""}
    mcap = run / "run.mcap"
    with mcap.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        counts = {
            summary.channels[i].topic: n
            for i, n in summary.statistics.channel_message_counts.items()
        }
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert set(counts) == TOPICS
    rows = np.genfromtxt(run / "cycles.csv", delimiter=",", names=True)
    assert counts[topics.CYCLE] == rows.size == meta["rows"]
    assert 10 <= counts[topics.SHAPE] <= 40  # 1.6 s of insertion at ~20 Hz
    assert 6 <= counts[topics.PATH] <= 11  # at 5 Hz, and the last at the end
    assert counts[topics.FBG_FRAMES] >= rows.size

    # The cycles are cycles.csv's rows, column for column.
    cycles = _messages(mcap, topics.CYCLE)
    assert [c["depth_mm"] for c in cycles] == pytest.approx(rows["depth_mm"].tolist())
    assert [c["tip_estimate_mm"] for c in cycles] == pytest.approx(rows["tip_estimate_mm"])

    # The tip's path so far (Fig 14 in one message): the rows where it reached each next
    # 0.25 mm of depth, the last message up to the end of the insertion.
    paths = _messages(mcap, topics.PATH)
    last = paths[-1]
    n = len(last["depth_mm"])
    keys = ("tip_estimate_mm", "tip_planned_mm", "tip_true_mm")
    assert all(len(last[k]) == n for k in keys)
    assert [len(p["depth_mm"]) for p in paths] == sorted(len(p["depth_mm"]) for p in paths)
    assert np.all(np.diff(last["depth_mm"]) >= topics.PATH_STEP_MM - 1e-9)
    assert last["depth_mm"][-1] > 8.0 - 2 * topics.PATH_STEP_MM and n > 20
    # (the first row at that depth: cycles.csv has 9 significant digits)
    at = [
        int(np.flatnonzero(np.isclose(rows["depth_mm"], d, rtol=1e-8))[0]) for d in last["depth_mm"]
    ]
    for key in keys:
        assert last[key] == pytest.approx(rows[key][at].tolist()), key

    # Every CAN frame decodes, with cantools, from the DBC attached to the file.
    db = cantools.database.load_string(attachments["hilctl.dbc"].decode(), database_format="dbc")
    frames = _messages(mcap, topics.CAN_FRAMES)
    assert len(frames) > 3 * rows.size
    assert {f["direction"] for f in frames} == {"tx", "rx"}
    for frame in frames:
        decoded = db.decode_message(frame["id"], bytes(frame["data"]), decode_choices=False)
        assert decoded == frame["signals"], frame
        assert db.get_message_by_frame_id(frame["id"]).name == frame["name"]
    names = {f["name"] for f in frames}
    assert {"DriveCommand", "DriveStatus", "StageStatus", "Sync"} <= names

    assert set(attachments) == {"hilctl.dbc", "config.json", "plan.json", "fbg_calibration.json"}
    assert json.loads(attachments["config.json"]) == json.loads(
        (run / "config.json").read_text(encoding="utf-8")
    )
    assert json.loads(attachments["plan.json"])["force_n"] < 0
    hilctl = metadata["hilctl"]
    assert hilctl["run"] == "rl-apid-01" and hilctl["seed"] == str(meta["seed"])
    assert hilctl["session"] == run.parent.name and hilctl["git_revision"] == meta["git_revision"]
    assert hilctl["hilctl_version"] == meta["hilctl_version"]
    said = _messages(mcap, topics.EVENTS)
    events = [e["event"] for e in said]
    assert events[0] == "activated" and events[-2:] == ["done", "end_effector_identity"]
    # Who the end effector said it was goes with the file (and meta.json), as it said it.
    identity = {k: v for k, v in said[-1].items() if k not in ("event", "t_s")}
    assert identity == meta["result"]["end_effector"] and identity["matches"] is True

    # Lichtblick and Foxglove read every JSON schema in the file (else a topic cannot be
    # plotted), and the messages are what their schemas say: NaN as null in a number.
    with mcap.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {
        summary.channels[c].topic: json.loads(summary.schemas[summary.channels[c].schema_id].data)
        for c in summary.channels
        if summary.channels[c].message_encoding == "json"
    }
    assert set(schemas) == TOPICS - {topics.SHAPE}
    for topic, schema in schemas.items():
        assert _lichtblick_refuses(schema) == [], topic
        for message in _messages(mcap, topic)[:50]:
            assert _conforms(message, schema) == [], (topic, message)
    fbg = _messages(mcap, topics.FBG_FRAMES)[0]
    assert len(fbg["wavelengths_nm"]) == fbg["fibres"] * fbg["gratings"] == 18
    assert all(isinstance(v, float) for v in fbg["wavelengths_nm"])
    assert all(set(f["signals"]) <= set(topics.signal_names()) for f in frames)


def _stream(path: Path) -> tuple[dict[str, int], float]:
    """Messages per topic in a file that may have no end (read as a stream, record by
    record), and the last cycle's run time."""
    counts: dict[str, int] = {}
    channels: dict[int, str] = {}
    last = -1.0
    try:
        for record in StreamReader(io.BytesIO(path.read_bytes())).records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                topic = channels[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
                if topic == topics.CYCLE:
                    last = json.loads(record.data)["time_s"]
    except (EndOfFile, RecordLengthLimitExceeded):
        # Cut where the writer died: the end of the file, or the chunk it had open (its
        # length is written when it closes, and is all ones until then).
        pass
    return counts, last


@pytest.mark.slow
@pytest.mark.parametrize("kill", ["the run", "the run and the recorder"])
def test_a_run_killed_mid_insertion_leaves_an_mcap_that_opens(tmp_path: Path, kill: str) -> None:
    """SIGKILL mid-insertion. The run alone: its recorder, left behind, finishes the file
    with everything the run had recorded. The run and its recorder at once: the file has
    no end, a streaming reader opens it, and it runs up to the last chunk flushed."""
    session = _session(tmp_path, 60.0, speed_mm_s=1.0)  # 60 000 cycles, ~10 s
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hilctl", "session", "run", str(session), "--out", str(out),
         "--jobs", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    mcap = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        found = list(out.glob("rec-*/rl-apid-01/run.mcap"))
        if found and found[0].stat().st_size > 3_000_000:  # chunks closed, the run going on
            mcap = found[0]
            break
        time.sleep(0.05)
    assert mcap is not None, "no run.mcap grew"
    if kill == "the run":
        proc.kill()
    else:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    (run,) = out.glob("rec-*/rl-apid-01")
    assert (run / "INCOMPLETE").exists()
    if kill == "the run":  # the orphaned recorder finishes the file: its closing magic
        deadline = time.monotonic() + 60.0
        while not mcap.read_bytes().endswith(b"\x89MCAP0\r\n"):
            assert time.monotonic() < deadline, "the orphaned recorder did not finish the file"
            time.sleep(0.2)
    counts, last_t = _stream(mcap)
    assert counts.get(topics.CYCLE, 0) > 1000 and counts.get(topics.CAN_FRAMES, 0) > 3000
    assert 1.0 < last_t < 60.0  # it stops mid-insertion, where the kill came
    if kill == "the run":
        with mcap.open("rb") as f:
            summary = make_reader(f).get_summary()  # finished: it has its summary
        assert summary is not None
        n = {
            summary.channels[i].topic: c
            for i, c in summary.statistics.channel_message_counts.items()
        }
        assert n[topics.CYCLE] == counts[topics.CYCLE]


def test_a_recorder_killed_mid_run_stops_the_run_safely_and_says_so(tmp_path: Path) -> None:
    """SIGKILL to the recorder while a session records: the run stops safely (an insertion
    nobody records is not an experiment), the session ends there, meta.json says the file
    is not complete and why, INCOMPLETE says why the run stopped. (What the file holds
    after a kill: test_a_run_killed_mid_insertion_leaves_an_mcap_that_opens.)"""
    from hilctl.config import HilctlConfig
    from hilctl.control.observer import Observers
    from hilctl.experiments.session import create_session_dir, lockstep_runner, run_prepared
    from hilctl.recording import RecorderProcess

    session = _session(tmp_path, 40.0, speed_mm_s=2.0, reps=2)  # 20 000 cycles
    prepared = create_session_dir(session, tmp_path / "out")
    with RecorderProcess() as recorder:
        run = lockstep_runner(lambda: "")

        class KillAtCycle:  # an observer: the recorder killed at a cycle of the run
            def __init__(self) -> None:
                self.n = 0
                self.killed_at = 0

            def on_cycle(self, row: tuple[float, ...]) -> None:
                self.n += 1
                if self.n == 2000:
                    self.killed_at = self.n
                    recorder.proc.kill()
                    recorder.proc.wait()  # dead before the run goes on

            def on_can(self, *args: Any) -> None:
                pass

            on_fbg = on_event = on_can

        killer = KillAtCycle()

        def kill_mid_run(cfg: HilctlConfig, c: str, seed: int, plan: Any, observer: Any) -> Any:
            return run(cfg, c, seed, plan, Observers(killer, observer))

        ok, interrupted = run_prepared(prepared, kill_mid_run, recorder, lockstep=True)
    assert (ok, interrupted) == (False, False)
    runs = sorted(p.name for p in prepared.root.iterdir() if p.is_dir())
    assert runs == ["rl-apid-01"]  # the session ended at the run that lost its recorder
    run_dir = prepared.root / "rl-apid-01"
    meta = json.loads((run_dir / "meta.json").read_text(encoding="utf-8"))
    assert meta["result"]["state"] == "safe_stop" and meta["complete"] is False
    assert "recording failed" in meta["result"]["stop_reason"], meta["result"]
    assert "recorder process" in meta["result"]["stop_reason"]
    assert meta["recording"]["complete"] is False and meta["recording"]["note"]
    assert "recording failed" in (run_dir / "INCOMPLETE").read_text(encoding="utf-8")
    # stopped at the next batch, every row kept in cycles.csv
    assert killer.killed_at <= meta["rows"] <= killer.killed_at + 512


@pytest.mark.parametrize("form", FORMS)
def test_a_frame_the_columns_cannot_hold_is_refused_and_counted(form: str) -> None:
    from hilctl.core.frames import WavelengthFrame
    from hilctl.recording.rings import CYCLES, FBG, RX, TX, Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=4, columns=12, can=2, fbg=3, fbg_values=18))
    try:
        fbg = [
            WavelengthFrame(1, 0, np.zeros((3, 5))),  # not the layout's shape
            WavelengthFrame(2, 0, np.zeros((3, 6), dtype=np.float32)),  # not doubles
            WavelengthFrame(3, 1, np.ones((3, 6))),
            WavelengthFrame(4, 2, np.ones((3, 6))),  # no room
        ]
        rings.add_cycles([0.001], [0, 0, 4], [], [], fbg, 1)
        cursor = Cursor()
        _, kept = rings.read(cursor)
        assert (rings.count(FBG), rings.refused(FBG), rings.malformed()) == (3, 1, 2)
        assert kept["seq"].tolist() == [1, 2, 3] and kept["t"].tolist() == [0.001] * 3
        assert np.isnan(kept["wl"][:2]).all() and kept["wl"][2].tolist() == [1.0] * 18
        assert rings.count(CYCLES) == 1
        frames = [can.Message(arbitration_id=0x100 + k, data=bytes([k] * 8)) for k in range(3)]
        rings.add_cycles([0.002], [3, 0, 0], _given_as(form, frames), [], [], 2)  # one too many
        got, _ = rings.read(cursor)
        assert (rings.count(TX), rings.refused(TX), rings.count(RX)) == (2, 1, 0)
        assert got["id"].tolist() == [0x100, 0x101] and got["tx"].tolist() == [1, 1]
        assert got["t"].tolist() == [0.002, 0.002] and rings.count(CYCLES) == 2
        rings.add_cycles([0.003], [0, 0, 1], [], [], fbg[3:], 3)  # still no room
        got, kept = rings.read(cursor)
        assert len(got) == len(kept) == 0 and rings.refused(FBG) == 2
    finally:
        rings.close()
        rings.unlink()


@pytest.mark.parametrize("form", FORMS)
def test_marks_the_column_cannot_hold_are_refused_and_counted_and_the_rest_kept(
    form: str,
) -> None:
    """More cycles than the marks column holds (the Recorder grew past the run's worst
    case): the marks that fit are kept, each at its time and with its counts, the rest
    refused and counted, and the frames of the cycles kept all have a cycle."""
    from hilctl.recording.rings import MARKS, TX, Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=1, columns=12, can=16, fbg=1, fbg_values=18))  # 3 marks
    try:
        frames = [can.Message(arbitration_id=0x80, data=bytes([k + 1] * 8)) for k in range(5)]
        times = [0.001 * (k + 1) for k in range(5)]
        marks = [count for k in range(5) for count in (k + 1, 0, 0)]
        rings.add_cycles(times, marks, _given_as(form, frames), [], [], 1)
        assert (rings.count(MARKS), rings.refused(MARKS)) == (3, 2)
        assert rings.marks[:3].tolist() == [
            [0.001, 1.0, 0.0, 0.0],
            [0.002, 2.0, 0.0, 0.0],
            [0.003, 3.0, 0.0, 0.0],
        ]
        got, _ = rings.read(Cursor())
        assert rings.count(TX) == 5
        assert got["t"].tolist() == [0.001, 0.002, 0.003]  # the frames of the kept marks
        assert [bytes(d)[:1] for d in got["data"]] == [b"\x01", b"\x02", b"\x03"]
    finally:
        rings.close()
        rings.unlink()


def test_a_frame_whose_wavelengths_are_not_in_order_in_memory_is_kept_whole() -> None:
    """Wavelengths that are a view (a transpose, Fortran order) cannot be joined as bytes:
    they are copied in C order, with every other frame of the batch as it was."""
    from hilctl.core.frames import WavelengthFrame
    from hilctl.recording.rings import Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=4, columns=12, can=2, fbg=4, fbg_values=18))
    try:
        wl = np.arange(18.0).reshape(3, 6)
        fbg = [
            WavelengthFrame(1, 0, wl),
            WavelengthFrame(2, 0, np.ascontiguousarray(wl.T).T),  # (3, 6), not C order
            WavelengthFrame(3, 0, np.asfortranarray(wl)),
        ]
        rings.add_cycles([0.001], [0, 0, 3], [], [], fbg, 1)
        _, kept = rings.read(Cursor())
        assert [k.tolist() for k in kept["wl"]] == [wl.ravel().tolist()] * 3
        assert rings.malformed() == 0
    finally:
        rings.close()
        rings.unlink()


@pytest.mark.parametrize("form", FORMS)
def test_a_payload_longer_than_classic_cans_is_kept_cut_to_8_bytes_with_its_length(
    form: str,
) -> None:
    """A CAN FD frame (12 bytes) or a python-can Message with any longer payload (300) on the
    bus: its first 8 bytes kept, its length said (at most 255), the other frames whole."""
    from hilctl.recording.rings import Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=4, columns=12, can=4, fbg=1, fbg_values=18))
    try:
        frames = [
            can.Message(arbitration_id=0x100, data=bytes(range(8))),
            can.Message(arbitration_id=0x101, data=bytes(range(12)), is_fd=True),
            can.Message(arbitration_id=0x102, data=bytes(300)),
        ]
        rings.add_cycles([0.001], [0, 3, 0], [], _given_as(form, frames), [], 1)
        got, _ = rings.read(Cursor())
        assert got["len"].tolist() == [8, 12, 255] and got["tx"].tolist() == [0, 0, 0]
        assert [bytes(d).ljust(8, b"\0") for d in got["data"]] == [
            bytes(range(8)),
            bytes(range(8)),
            bytes(8),
        ]
    finally:
        rings.close()
        rings.unlink()


@example(splits=[0, 0, 0, 0, 0], form="messages")
@example(splits=[3, 1, 2], form="taken")
@given(st.lists(st.integers(0, 3), min_size=1, max_size=12), st.sampled_from(FORMS))
def test_a_batch_of_cycles_keeps_each_frame_at_its_cycle_in_the_order_it_came(
    splits: list[int], form: str
) -> None:
    """Frames given over batches of any size (a batch per entry of ``splits``: its cycles)
    read back each at its cycle's time, sent before received within a cycle, every byte
    and length as given, whatever the batches and however often the reader reads."""
    from hilctl.core.frames import WavelengthFrame
    from hilctl.recording.rings import CYCLES, Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=64, columns=12, can=128, fbg=64, fbg_values=18))
    try:
        expected_can, expected_fbg, cursor = [], [], Cursor()
        got_can, got_fbg = [], []
        cycle = 0
        for batch, cycles in enumerate(splits):
            tx, rx, fbg, marks, times = [], [], [], [], []
            for _ in range(cycles):
                cycle += 1
                t = cycle / 1000
                for k in range(cycle % 3):
                    tx.append(can.Message(arbitration_id=0x80 + k, data=bytes([cycle, k] * 4)))
                    expected_can.append((t, 0x80 + k, bytes([cycle, k] * 4), 8, 1))
                for _ in range(cycle % 2):
                    rx.append(can.Message(arbitration_id=0x110, data=bytes([9, cycle, 0])))
                    expected_can.append((t, 0x110, bytes([9, cycle, 0]), 3, 0))
                fbg.append(WavelengthFrame(cycle, 10 * cycle, np.full((3, 6), float(cycle))))
                expected_fbg.append((t, cycle, 10 * cycle))
                times.append(t)
                marks += (len(tx), len(rx), len(fbg))
            rings.add_cycles(times, marks, _given_as(form, tx), _given_as(form, rx), fbg, cycle)
            if batch % 2:  # the reader reads after some batches only
                got, kept = rings.read(cursor)
                got_can += got.tolist()
                got_fbg += kept.tolist()
        got, kept = rings.read(cursor)
        got_can += got.tolist()
        got_fbg += kept.tolist()
        assert [(t, i, d.ljust(8, b"\0")[:n], n, tx) for t, i, d, n, tx in got_can] == (
            expected_can
        )
        assert [(t, seq, stamp) for t, seq, stamp, _ in got_fbg] == expected_fbg
        assert all(wl.tolist() == [float(seq)] * 18 for _, seq, _, wl in got_fbg)
        assert rings.count(CYCLES) == cycle
    finally:
        rings.close()
        rings.unlink()


def test_frames_are_taken_as_they_pass_and_none_is_held() -> None:
    """What a recording takes of each CAN frame (its ID, payload and length) keeps no
    reference to the frame: once the loop has let it go, it is gone."""
    from hilctl.recording.rings import TakenFrames

    taken = TakenFrames()
    msgs = [
        can.Message(arbitration_id=0x100, data=bytes(range(8))),
        can.Message(arbitration_id=0x101, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x102, data=bytes(12), is_fd=True),
    ]
    for msg in msgs:
        before = sys.getrefcount(msg)
        taken.take(msg)
        assert sys.getrefcount(msg) == before
    assert taken.ids == [0x100, 0x101, 0x102] and taken.lens == [8, 3, 12]
    assert taken.payloads() == [bytes(range(8)), b"\x01\x02\x03", bytes(12)]


def test_wavelengths_that_are_no_array_are_kept_as_nan_and_counted() -> None:
    """A frame whose wavelengths are a list of the layout's number of floats (or None): kept
    without them and counted, the batch's other frames whole. (numpy reads ``dtype ==
    None`` as float64: such a list passed the check, and its missing ``.size`` stopped the
    recording.)"""
    from hilctl.core.frames import WavelengthFrame
    from hilctl.recording.rings import Cursor, Rings, Sizes

    rings = Rings(Sizes(cycles=4, columns=12, can=2, fbg=3, fbg_values=18))
    try:
        fbg = [
            WavelengthFrame(1, 0, [1.0] * 18),  # type: ignore[arg-type]
            WavelengthFrame(2, 0, None),  # type: ignore[arg-type]
            WavelengthFrame(3, 0, np.ones((3, 6))),
        ]
        rings.add_cycles([0.001], [0, 0, 3], [], [], fbg, 1)
        _, kept = rings.read(Cursor())
        assert kept["seq"].tolist() == [1, 2, 3] and rings.malformed() == 2
        assert np.isnan(kept["wl"][:2]).all() and kept["wl"][2].tolist() == [1.0] * 18
    finally:
        rings.close()
        rings.unlink()


def test_a_payload_that_is_no_byte_buffer_never_raises_into_the_run() -> None:
    """A frame whose payload was set by hand to a list of ints, or to None: the recording
    takes its bytes (or none) and raises nothing into the loop that sent it, and the
    columns stay in step (one ID, one length, its bytes, per frame)."""
    from hilctl.recording.rings import TakenFrames

    odd = [can.Message(arbitration_id=0x100, data=b"\x01") for _ in range(3)]
    odd[1].data, odd[2].data = [7, 8], None  # type: ignore[assignment]
    taken = TakenFrames()
    for msg in odd:
        taken.take(msg)
    assert taken.ids == [0x100] * 3 and taken.lens == [1, 2, 0]
    assert taken.payloads() == [b"\x01", b"\x07\x08", b""]


def test_a_recorder_that_stops_reading_never_blocks_its_sender() -> None:
    """A stalled recorder (SIGSTOP) makes sends fail at once: the loop that sends an event
    is never held up."""
    from hilctl.recording import RecorderProcess

    process = RecorderProcess()
    os.kill(process.proc.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        sent = 0
        while process.send(("event", "r", 0.0, "e", {"pad": "x" * 1000})) and sent < 100_000:
            sent += 1
        assert sent < 100_000 and "takes no more messages" in process.error
        assert time.monotonic() - t0 < 5.0
    finally:
        os.kill(process.proc.pid, signal.SIGKILL)
        process.proc.wait()
        process.conn.close()


def test_a_recording_that_fails_mid_run_stops_the_run_safely(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hilctl.config import HilctlConfig
    from hilctl.experiments.simulate import nominal_plan, run_lockstep, with_overrides
    from hilctl.recording import RecorderProcess, Recording
    from hilctl.recording.rings import Rings

    cfg = with_overrides(HilctlConfig(), insertion={"depth_mm": 3.0})
    plan = nominal_plan(cfg)
    calls = {"n": 0}
    original = Rings.add_cycles

    def failing(self: Rings, *args: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # the second batch (cycle 513 in lockstep): mid-run
            raise RuntimeError("injected into add_cycles")
        original(self, *args)

    monkeypatch.setattr(Rings, "add_cycles", failing)
    with RecorderProcess() as recorder:
        rec = Recording.start(recorder, tmp_path, cfg, plan, {"seed": "1"}, lockstep=True)
        out = run_lockstep(cfg, "rl-apid", seed=1, plan=plan, observer=rec).figures
        said = rec.close()
    assert out["state"] == "safe_stop"
    assert out["stop_reason"] == (
        "recording failed (cycle): RuntimeError: injected into add_cycles"
    ), out["stop_reason"]
    assert 500 < out["cycles"] < 600  # stopped at that batch
    assert said["complete"] is False and "injected into add_cycles" in said["note"]
    assert calls["n"] == 2  # no batch handed over after the failure


@pytest.mark.parametrize("kind", ["lockstep", "lockstep, live view", "other bus"])
def test_a_lockstep_run_hands_its_frames_over_in_batches_of_512_cycles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """A lockstep run whose recorder serves no live view hands over LOCKSTEP_BATCH_CYCLES
    cycles a batch (the first one cycle, the last what is left). With a live view (the
    daemon's recorder, a lockstep session included: a viewer sees a batch's cycles at once),
    or in real time, BATCH_S of cycles at their rate, at most BATCH_CYCLES. Here: a recorder
    that says it serves a live view, and a recording told its run is not lockstep."""
    from hilctl.config import HilctlConfig
    from hilctl.experiments.simulate import nominal_plan, run_lockstep, with_overrides
    from hilctl.recording import RecorderProcess, Recording
    from hilctl.recording import run as recording
    from hilctl.recording.rings import Rings

    cfg = with_overrides(HilctlConfig(), insertion={"depth_mm": 8.0})
    plan = nominal_plan(cfg)
    sizes: list[int] = []
    original = Rings.add_cycles

    def counted(self: Rings, times: Any, *args: Any) -> None:
        sizes.append(len(times))
        original(self, times, *args)

    monkeypatch.setattr(Rings, "add_cycles", counted)
    with RecorderProcess() as recorder:
        if kind == "lockstep, live view":
            monkeypatch.setattr(recorder, "live_port", 8765)
        meta = {"seed": "1"}
        rec = Recording.start(recorder, tmp_path, cfg, plan, meta, lockstep=kind != "other bus")
        out = run_lockstep(cfg, "rl-apid", seed=1, plan=plan, observer=rec).figures
        said = rec.close()
    assert out["state"] == "done" and said["complete"], said
    rows = int(out["cycles"])
    assert sum(sizes) >= rows and sizes[0] == 1
    if kind == "lockstep":
        assert sizes[1:-1] == [recording.LOCKSTEP_BATCH_CYCLES] * (len(sizes) - 2)
        assert len(sizes) >= 4  # 8 mm: ~1 600 cycles
    else:
        assert max(sizes) <= recording.BATCH_CYCLES and len(sizes) > rows // 128


def test_every_event_is_what_the_events_schema_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each kind of event, through the code that makes it, into a file: a run's
    activation and end, then (the loop kept) a stop, a CAN fault, an FBG frame out of
    order, an internal error, an overrun warning and an operator's request, and the
    recorder's notes of a column too small for the run's frames and of an FBG frame of the
    wrong shape. Each message carries only its schema's fields, of its schema's types."""
    import hilctl.recording.run as recording
    from hilctl.config import HilctlConfig
    from hilctl.control.realtime import Overruns
    from hilctl.experiments.simulate import nominal_plan, run_lockstep, with_overrides
    from hilctl.recording import RecorderProcess, Recording
    from hilctl.recording.rings import Sizes

    def few_can_frames(cycles: int, columns: int, can: int, fbg: int, values: int) -> Sizes:
        return Sizes(cycles, columns, 40, fbg, values)

    monkeypatch.setattr(recording, "Sizes", few_can_frames)
    cfg = with_overrides(HilctlConfig(), insertion={"depth_mm": 2.0})
    plan = nominal_plan(cfg)
    recorder = RecorderProcess()
    rec = Recording.start(recorder, tmp_path, cfg, plan, {"seed": "1"}, lockstep=True)
    run = run_lockstep(cfg, "rl-apid", seed=1, plan=plan, observer=rec)
    assert run.figures["state"] == "done" and run.loop is not None
    events = run.loop.events
    run.loop.safe_stop("a test's stop")
    events.can_fault("crc", "DriveStatus: bad CRC")
    events.frame_fault("timestamp went back 30.000 ms")
    events.sink = lambda name, fields: None  # internal_error goes to the sink and the observer
    events.internal_error("controller", "ValueError: a test's", ValueError("a test's"))
    lateness = Overruns()
    lateness.woke(3, 0.0031, 0.0002)
    warning = lateness.warning(1.0)
    assert warning is not None
    events.emit("overrun", warning)
    rec.on_event(2.0, "operator_request", {"request": "abort", "uid": 1000, "pid": 4242})
    rec.on_event(2.0, "end_effector_identity", run.figures["end_effector"])
    from hilctl.core.frames import WavelengthFrame

    rec.on_fbg(2.0, WavelengthFrame(10**6, 0, np.zeros((3, 5))))  # not the layout's shape
    rec.close()
    recorder.close()  # its file finished

    mcap = tmp_path / "run.mcap"
    got = _messages(mcap, topics.EVENTS)
    kinds = [e["event"] for e in got]
    assert kinds[:2] == ["activated", "done"]
    assert set(kinds) == set(topics.EVENT_NAMES)
    with mcap.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (schema,) = [
        json.loads(summary.schemas[c.schema_id].data)
        for c in summary.channels.values()
        if c.topic == topics.EVENTS
    ]
    assert _lichtblick_refuses(schema) == []
    for message in got:
        assert _conforms(message, schema) == [], message
        assert set(message) > {"t_s", "event"} or message["event"] == "activated"
    full = [e for e in got if e["event"] == "recording_full"]
    assert {e["column"] for e in full} == {"can tx", "can rx"}
    assert all(e["refused"] > 0 and e["t_s"] >= got[1]["t_s"] for e in full)


def test_each_can_frame_is_written_with_cantools_signals_or_none() -> None:
    """The writer's CAN path on frames a session never sends: a payload shorter than its
    message (no signals), one longer (its first 8 bytes kept and decoded), an ID
    the DBC lacks (no name, no signals), and trailing zero bytes kept."""
    from types import SimpleNamespace

    from hilctl.io.protocol import Codec
    from hilctl.recording.encode import RunFile, drain
    from hilctl.recording.rings import Rings, Sizes

    codec = Codec.load(strict=False)
    good = codec.encode("StageStatus", {"State": 1, "DepthMm": 12.5, "SpeedMmS": 5.0})
    db = cantools.database.load_string(codec.db.as_dbc_string(), database_format="dbc")
    stage = db.get_message_by_name("StageStatus")
    frames = [
        good,
        can.Message(arbitration_id=good.arbitration_id, data=good.data[:-1]),  # short
        can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data) + b"\x07\x09"),
        can.Message(arbitration_id=0x7AB, data=b"\x01\x00\x00"),  # not in the DBC
    ]
    logged: list[dict[str, Any]] = []
    sink = SimpleNamespace(
        base=SimpleNamespace(log=lambda p, t, s: logged.append(json.loads(p))),
        log=lambda message, log_time: None,  # the needle's shape (a SceneUpdate)
    )
    rings = Rings(Sizes(cycles=4, columns=12, can=8, fbg=1, fbg_values=18))
    try:
        rings.add_cycles([0.001], [4, 0, 0], frames, [], [], 1)
        start = SimpleNamespace(t0_ns=0, fbg_shape=(3, 6), guide_to_tissue_mm=40.0)
        channels = dict.fromkeys(TOPICS, sink)
        writer = SimpleNamespace(flush=lambda: None)
        drain(RunFile(start, rings, writer, channels, codec, None), None)  # type: ignore[arg-type]
    finally:
        rings.close()
        rings.unlink()
    whole, short, long, unknown = [m for m in logged if "direction" in m]
    expected = stage.decode(bytes(good.data), decode_choices=False)
    assert whole["signals"] == expected and whole["name"] == "StageStatus"
    assert whole["data"] == list(good.data)
    assert short["signals"] == {} and short["data"] == list(good.data[:-1])
    assert stage.length == 8  # the longer payload is cut to 8 bytes, decoded as the whole
    assert long["signals"] == expected and long["data"] == list(good.data)
    assert unknown == {**unknown, "name": "", "signals": {}, "data": [1, 0, 0], "id": 0x7AB}


def test_the_recorder_runs_only_on_a_core_no_one_else_wants() -> None:
    """SCHED_IDLE, whatever its owner's policy: a run sharing a core with it loses next to
    nothing (a nice value still takes a share of the core), and a SCHED_FIFO daemon's
    recorder can never hold up the loop."""
    from hilctl.recording import RecorderProcess

    proc = RecorderProcess()
    try:
        # At once: its start (its imports) already runs below everything, not only once
        # its own main() has said so (a SCHED_FIFO owner's child would inherit SCHED_FIFO).
        assert os.sched_getscheduler(proc.proc.pid) == os.SCHED_IDLE
        time.sleep(2.0)  # its main() sets the policy again: it stays
        assert proc.alive and os.sched_getscheduler(proc.proc.pid) == os.SCHED_IDLE
    finally:
        proc.close()


def test_the_recording_bench_computes_its_costs_from_its_runs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``hilctl bench lockstep --recording`` with runs of known length (each unrecorded run
    1 s, each recorded one 1.1 s, 10 % more): the three costs are 10 %, the interval is
    10 % at both ends, and the runs alternate which goes first."""
    from hilctl.config import HilctlConfig
    from hilctl.devtools import lockstep_bench

    order: list[str] = []

    def plain(cfg: Any, controller: str, seed: int = 0, plan: Any = None) -> dict[str, Any]:
        order.append("plain")
        return {"wall_s": 1.0, "cycles": 100}

    def recorded(*args: Any) -> tuple[float, float]:
        order.append("recorded")
        return 1.1, 0.01

    monkeypatch.setattr(lockstep_bench, "simulate", plain)
    monkeypatch.setattr(lockstep_bench, "_recorded_run", recorded)
    monkeypatch.setattr(lockstep_bench, "nominal_plan", lambda cfg: None)
    out = lockstep_bench.bench_lockstep(HilctlConfig(), runs=4, recording=True)
    assert out["recording_cost_pct"] == pytest.approx(10.0)
    assert out["recording_cost_pct_paired_median"] == pytest.approx(10.0)
    assert out["recording_cost_pct_paired_ci90"] == pytest.approx([10.0, 10.0])
    # warm-ups first (one of each), then each seed's pair, in turn either way round
    assert order[2:] == ["plain", "recorded", "recorded", "plain"] * 2


def test_the_bench_interval_brackets_the_median_of_what_varies() -> None:
    from hilctl.devtools.lockstep_bench import median_ci90

    lo, hi = median_ci90([1.0, 2.0, 3.0, 4.0, 100.0])
    assert 1.0 <= lo < 3.0 < hi <= 100.0


def test_a_recorder_synced_has_finished_the_file_of_every_run_that_ended(tmp_path: Path) -> None:
    """``RecorderProcess.sync``: once it answers, the file of a run that ended before it
    is whole (its summary and footer written: the mcap reader's non-streaming path reads
    it), whatever the recorder had left to write when the run ended."""
    from hilctl.config import HilctlConfig
    from hilctl.experiments.simulate import nominal_plan, run_lockstep, with_overrides
    from hilctl.recording import RecorderProcess, Recording

    cfg = with_overrides(
        HilctlConfig(),
        insertion={"depth_mm": 4.0},
        seeds={"depths_mm": [2.0, 4.0]},
        plan={"force_stop_depth_mm": 3.0},
    )
    plan = nominal_plan(cfg)
    process = RecorderProcess()
    try:
        rec = Recording.start(process, tmp_path, cfg, plan, {"seed": "1"}, lockstep=True)
        assert process.sync(), process.error  # the file is open
        # Held still through the run: when it ended, the recorder had all of it to write.
        os.kill(process.proc.pid, signal.SIGSTOP)
        try:
            out = run_lockstep(cfg, "rl-apid", seed=1, plan=plan, observer=rec).figures
        finally:
            os.kill(process.proc.pid, signal.SIGCONT)
        # Closed once it runs again: close() waits for the recorder to say the file is whole.
        closed = rec.close()
        assert closed["complete"], closed
        assert process.sync(), process.error
        with (tmp_path / "run.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.channel_message_counts  # every channel's count is written
        cycle_id = next(i for i, c in summary.channels.items() if c.topic == topics.CYCLE)
        assert summary.statistics.channel_message_counts[cycle_id] == out["cycles"]
    finally:
        process.close()
    assert not process.sync(timeout_s=1.0) and "recorder" in process.error
