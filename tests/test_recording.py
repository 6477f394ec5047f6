"""MCAP recordings: round trips, schemas alone, costs from samples, kills and clean stops."""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from hilo_protocol.config.schema import CostLegs, Phase
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.cost import CostWeights
from hilo_protocol.day_plan import DayPlan, Step, StepKind
from hilo_protocol.recording import (
    SAMPLE_COLUMNS,
    Recorder,
    Recording,
    RecordingNotFound,
    Topic,
    iter_costs,
    iter_events,
    iter_optimizer_states,
    list_recordings,
    load_trial,
    recording_path,
)
from hilo_protocol.recording.schemas import RECORDED_TOPICS
from hilo_protocol.scoring import score_trial
from hilo_protocol.storage.folder import ParticipantFolder

REPO = Path(__file__).resolve().parents[1]
CONFIG_YAML = textwrap.dedent("""\
    participant: {id: S1, trained_leg: left, untrained_stiffness: 50.0, seed: 1}
    cost: {w_effort: 3.0, w_tracking: 1.0, w_stiffness: 0.1, j_effort_nm: 40.0,
           j_tracking_deg: 2.0, j_stiffness_nm_per_rad: 400.0, normalisation: as_printed,
           legs: trained}
    """)
STEPS = tuple(Step(f"d1/bout1/trial{t}", 1, StepKind.TRIAL, Phase.optimisation, 20.0, 5.0,
                   bout=1, trial=t, generation=1) for t in (1, 2, 3))
BREAK = Step("d1/bout1/break", 1, StepKind.BREAK, Phase.optimisation, 300.0, bout=1)
PLAN = DayPlan(1, (*STEPS, BREAK), ())
RATE = 100.0


# -- helpers -----------------------------------------------------------------------------
def make_samples(seed: int, duration_s: float, stiffness: np.ndarray) -> SampleBlock:
    """Plausible samples of a trial: angles near a gait path, a dead band, PD torque."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * RATE)
    t = np.arange(n) / RATE
    phase = (t / 1.2) % 1.0
    ref = np.stack([np.stack([0.3 * np.sin(2 * np.pi * (phase + leg / 2)),
                              0.6 * np.sin(2 * np.pi * (phase + leg / 2)) ** 2], axis=1)
                    for leg in (0, 1)], axis=1)
    angle = ref + rng.normal(0, 0.03, ref.shape)
    err = ref - angle
    err = np.sign(err) * np.maximum(np.abs(err) - np.radians(1.0), 0.0)
    torque = np.clip(stiffness[None] * err, -40, 40)
    phase[rng.random(n) < 0.02] = np.nan  # gait phase unknown now and then
    return SampleBlock(t, angle, ref, err, torque, phase)


def split(block: SampleBlock, sizes: list[int]) -> list[SampleBlock]:
    """``block`` cut into consecutive blocks of ``sizes`` (cycled)."""
    out, i, k = [], 0, 0
    while i < len(block):
        n = sizes[k % len(sizes)]
        out.append(SampleBlock(*(getattr(block, f)[i:i + n] for f in (
            "time_s", "angle", "reference", "tracking_error", "torque", "phase"))))
        i, k = i + n, k + 1
    return out


def stiffness_of(step: Step) -> np.ndarray:
    k = np.full((2, 2), 50.0)
    k[0] = [100.0 + 10 * (step.trial or 0), 250.0]
    return k


def weights() -> CostWeights:
    return CostWeights()


class Session:
    """Drives a Recorder the way the engine does: journal-shaped events and blocks."""

    def __init__(self, recorder: Recorder) -> None:
        self.r = recorder
        self.seq = 0

    def emit(self, event: str, **fields: Any) -> dict[str, Any]:
        self.seq += 1
        record = {"seq": self.seq, "event": event, "time": "2026-01-01T10:00:00+0000", **fields}
        self.r.on_event(record)
        return record

    def trial(self, step: Step, seed: int, sizes: list[int], attempt: int = 1,
              complete: bool = True) -> SampleBlock:
        k = stiffness_of(step)
        self.emit("trial_started", step=step.id, day=1, phase="optimisation", attempt=attempt,
                  stiffness=k.tolist(), generation=1, bout=1, candidate=step.trial - 1,
                  sampled=k[0].tolist())
        samples = make_samples(seed, step.duration_s, k)
        for b in split(samples, sizes):
            self.r.on_samples(step, b)
        if complete:
            cost = score_trial(samples, k, step.discard_s, 0, CostLegs.trained, weights())
            self.emit("trial_completed", step=step.id, day=1, phase="optimisation",
                      attempt=attempt, status="completed", generation=1, bout=1,
                      candidate=step.trial - 1, sampled=k[0].tolist(),
                      trained_stiffness=k[0].tolist(), stiffness=k.tolist(),
                      damping=(10 * np.sqrt(k)).tolist(),
                      cost={"total": cost.total, "effort": cost.effort,
                            "tracking": cost.tracking, "stiffness": cost.stiffness},
                      n_samples=len(samples), discard_s=step.discard_s, device_state={})
        return samples


def new_recorder(folder: ParticipantFolder, session: int = 1, **options: Any) -> Recorder:
    """A recorder of day 1 on a fake wall clock; a chunk per second of samples, as at
    the device's pace (``pace_s=0``), unless ``options`` say otherwise."""
    clock = iter(range(1_700_000_000_000_000_000, 1 << 62, 1_000_000))
    options = {"pace_s": 0.0, **options}
    return Recorder(recording_path(folder.recordings, 1, session), config_yaml=CONFIG_YAML,
                    plan=PLAN, participant="S1", study="test", day=1,
                    wall_ns=lambda: next(clock), **options)


def full_session(folder: ParticipantFolder, **options: Any) -> dict[str, SampleBlock]:
    """Three trials, a generation asked and told, a break; closed cleanly."""
    with new_recorder(folder, **options) as r:
        s = Session(r)
        s.emit("session_started", day=1, resumed=False)
        s.emit("generation_asked", generation=1, candidates=[
            {"index": i, "sampled": [1.0 * i, 2.0], "applied": [1.0 * i, 2.0]} for i in range(3)])
        samples = {st.id: s.trial(st, i, [37, 100, 250, 3]) for i, st in enumerate(STEPS)}
        s.emit("generation_told", generation=1, costs=[1.0, 2.0, 3.0], mean=[1.0, 2.0],
               sigma=0.5, covariance=[[1.0, 0.0], [0.0, 1.0]])
        s.emit("break_started", step=BREAK.id, day=1, duration_s=300.0)
        s.emit("break_completed", step=BREAK.id, day=1, duration_s=300.0, device_state={})
        s.emit("session_ended", day=1, status="day_completed")
    return samples


@pytest.fixture
def folder(tmp_path: Path) -> ParticipantFolder:
    f = ParticipantFolder(tmp_path / "S1")
    f.create()
    return f


# -- a schema-only validator (jsonschema is not a dependency) ----------------------------
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool}


def _is(value: Any, kind: str) -> bool:
    if kind == "null":
        return value is None
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, _TYPES[kind])


def validate(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        assert any(_is(value, k) for k in kinds), f"{where}: {value!r:.60} is not {kinds}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: required {key!r} missing"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                validate(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            validate(item, schema["items"], f"{where}[{i}]")
    if isinstance(value, str) and schema.get("contentEncoding") == "base64":
        raw = base64.b64decode(value, validate=True)
        assert len(raw) % np.dtype(schema["x-dtype"]).itemsize == 0


# -- tests -------------------------------------------------------------------------------
def test_samples_round_trip_bit_exact(folder: ParticipantFolder) -> None:
    samples = full_session(folder)
    for step in STEPS:
        trial = load_trial(folder, step.id)
        want = samples[step.id]
        assert trial.status == "completed" and trial.complete and trial.attempt == 1
        for name in ("time_s", "angle", "reference", "tracking_error", "torque", "phase"):
            got = getattr(trial, name)
            assert got.dtype == np.float64 and got.shape == getattr(want, name).shape
            assert np.array_equal(got, getattr(want, name), equal_nan=True), name
        assert np.array_equal(trial.stiffness, stiffness_of(step))
        assert np.all(np.diff(trial.log_time_ns) == 10_000_000)  # 100 Hz on the timeline


def test_seeking_reader_lists_topics_and_schemas(folder: ParticipantFolder) -> None:
    full_session(folder)
    [path] = list_recordings(folder)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {str(t) for t in RECORDED_TOPICS} and "/joints" not in topics
    for topic, channel in topics.items():
        schema = summary.schemas[channel.schema_id]
        if topic == "/joint_samples":
            assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
            assert schema.name == "hilo/msg/JointSample"
            continue
        assert channel.message_encoding == "json"
        assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object"
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/costs"] == 3 and counts["/optimizer"] == 1 and counts["/config"] == 1
    assert counts["/joint_samples"] == 3 * 2000  # a message per sample
    # chunks of at most one second of samples (what a kill -9 can lose)
    sample_chunks = [c for c in summary.chunk_indexes
                     if set(c.message_index_offsets) == {topics["/joint_samples"].id}]
    assert len(sample_chunks) == 3 * 20
    assert all(c.message_end_time - c.message_start_time < 10**9 for c in sample_chunks)


def _sample_chunk_spans(path: Path) -> list[float]:
    """Seconds of samples each chunk of ``/joint_samples`` holds, in file order."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    [channel] = [c.id for c in summary.channels.values() if c.topic == "/joint_samples"]
    return [round((c.message_end_time - c.message_start_time) / 1e9 + 0.01, 2)
            for c in summary.chunk_indexes if set(c.message_index_offsets) == {channel}]


@pytest.mark.parametrize(("seconds_per_block", "spans"), [
    (0.0, [60.0, 60.0, 30.0]),  # faster than real time: 60-s chunks, then the rest
    (0.002, [60.0, 60.0, 30.0]),  # 500× real time: as fast, as far as the pace goes
    (1.0, [1.0] * 150),  # at the device's pace: a chunk per second of samples
    (0.25, [1.0] * 150),  # 4× real time: still a chunk per second (two at a time)
])
def test_chunks_of_samples_follow_the_wall_clock(tmp_path: Path, seconds_per_block: float,
                                                 spans: list[float]) -> None:
    """A chunk per second of samples at the device's pace (what a kill -9 can lose in
    the lab), at most 60 s of samples a chunk and one per attempt faster than that."""
    folder = ParticipantFolder(tmp_path / "S1")
    now = [0.0]
    step = dataclasses.replace(STEPS[0], duration_s=150.0)
    with new_recorder(folder, pace_s=0.5, monotonic=lambda: now[0]) as r:
        Session(r).emit("trial_started", step=step.id, day=1, attempt=1)
        for block in split(make_samples(1, 150.0, stiffness_of(step)), [100]):
            now[0] += seconds_per_block
            r.on_samples(step, block)
        Session(r).emit("trial_completed", step=step.id, day=1, attempt=1)
    [path] = list_recordings(folder)
    assert _sample_chunk_spans(path) == spans
    trial = load_trial(folder, step.id)
    assert len(trial) == 15_000 and np.all(np.diff(trial.time_s) > 0)


def ros2_messages(path: Path, topics: list[str] | None = None
                  ) -> list[tuple[str, int, Any]]:
    """(topic, log time, decoded message) of every message, decoded as Foxglove does:
    the mcap reader with the ROS 2 decoder (CDR) and plain JSON, none of our package."""
    out = []
    factory = Ros2DecoderFactory()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics):
            assert schema is not None
            if channel.message_encoding == "cdr":
                decoder = factory.decoder_for("cdr", schema)
                assert decoder is not None
                out.append((channel.topic, message.log_time, decoder(message.data)))
            else:
                out.append((channel.topic, message.log_time, json.loads(message.data)))
    return out


def test_every_message_decodes_with_its_schema_alone(folder: ParticipantFolder) -> None:
    full_session(folder)
    [path] = list_recordings(folder)
    seen = set()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert schema is not None
            seen.add(channel.topic)
            if channel.message_encoding == "json":
                body = json.loads(message.data)  # strict JSON: no NaN or Infinity
                validate(body, json.loads(schema.data), channel.topic)
    assert seen == {str(t) for t in RECORDED_TOPICS}


def test_foxglove_plots_numbers_one_message_per_sample(folder: ParticipantFolder) -> None:
    """What Foxglove's Plot panel needs: every joint field of ``/joint_samples`` a number,
    one message per sample, log time = the sample's device time (trial start + time_s)."""
    samples = full_session(folder)
    [path] = list_recordings(folder)
    decoded = ros2_messages(path, ["/joint_samples", "/steps", "/costs"])
    starts = {m["step"]: t for topic, t, m in decoded
              if topic == "/steps" and m["status"] == "started"}
    costs = {m["step"]: m for topic, _, m in decoded if topic == "/costs"}
    by_step: dict[str, list[tuple[int, Any]]] = {}
    for topic, t, m in decoded:
        if topic == "/joint_samples":
            by_step.setdefault(m.step, []).append((t, m))
    assert set(by_step) == {s.id for s in STEPS}
    for step in STEPS:
        got, want = by_step[step.id], samples[step.id]
        assert len(got) == costs[step.id]["n_samples"] == len(want)  # one per sample
        for i, (t, m) in enumerate(got):
            for name in ("time_s", "angle_left_hip", "angle_left_knee", "reference_left_hip",
                         "reference_left_knee", "torque_right_knee", "stiffness_left_hip"):
                value = getattr(m, name)
                assert type(value) is float, (name, value)  # a number, never a string
            assert m.attempt == 1
            assert t == starts[step.id] + round(m.time_s * 1e9)  # the sample's own time
            assert m.angle_left_hip == want.angle[i, 0, 0]  # bit for bit
            assert m.reference_right_knee == want.reference[i, 1, 1]
            assert m.stiffness_left_hip == stiffness_of(step)[0, 0]


def independent_cost(path: Path, step_id: str) -> tuple[float, float, float]:
    """Eq. 1 from the raw file: mcap, its ROS 2 decoder and json, none of our package."""
    cols: dict[str, list[float]] = {}
    completed = None
    for topic, _, m in ros2_messages(path, ["/joint_samples", "/costs"]):
        if topic == "/costs":
            if m["step"] == step_id:
                completed = m
            continue
        if m.step != step_id:
            continue
        for name in SAMPLE_COLUMNS:
            cols.setdefault(name, []).append(getattr(m, name))
    assert completed is not None
    c = {k: np.array(v) for k, v in cols.items()}
    keep = c["time_s"] >= completed["discard_s"] - 1e-9
    u = np.stack([c["torque_left_hip"][keep], c["torque_left_knee"][keep]], axis=1)
    e = np.degrees(np.stack([c["tracking_error_left_hip"][keep],
                             c["tracking_error_left_knee"][keep]], axis=1))
    effort = 3.0 / 40.0 * float(np.sum(u[:-1] ** 2)) / (len(u) - 1)
    tracking = 1.0 / 2.0 * float(np.sum(e**2)) / len(e)
    stiffness = 0.1 / 400.0 * float(np.sum(completed["stiffness"]))
    return effort, tracking, stiffness


def test_cost_recomputed_from_recorded_samples(folder: ParticipantFolder) -> None:
    full_session(folder)
    costs = {m.data["step"]: m.data["cost"] for m in iter_costs(folder)}
    [path] = list_recordings(folder)
    for step in STEPS:
        journaled = costs[step.id]
        trial = load_trial(folder, step.id)
        assert trial.cost == journaled
        again = trial.recompute_cost()  # the reader's arrays through score_trial
        assert again.total == journaled["total"]  # bit for bit
        assert (again.effort, again.tracking, again.stiffness) == (
            journaled["effort"], journaled["tracking"], journaled["stiffness"])
        effort, tracking, stiffness = independent_cost(path, step.id)
        assert effort == pytest.approx(journaled["effort"], rel=1e-12)
        assert tracking == pytest.approx(journaled["tracking"], rel=1e-12)
        assert stiffness == pytest.approx(journaled["stiffness"], rel=1e-12)


def test_events_costs_and_optimizer_topics(folder: ParticipantFolder) -> None:
    full_session(folder)
    events = [m.data for m in iter_events(folder)]
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    assert events[0]["event"] == "session_started" and events[-1]["event"] == "session_ended"
    times = [m.log_time_ns for m in iter_events(folder)]
    assert times == sorted(times)
    [state] = [m.data for m in iter_optimizer_states(folder)]
    assert state["generation"] == 1 and state["sigma"] == 0.5
    assert [c["index"] for c in state["population"]] == [0, 1, 2]
    rec = Recording(list_recordings(folder)[0])
    steps = [m.data for m in rec.messages([Topic.STEPS])]
    assert [(d["step"], d["status"]) for d in steps][-2:] == [(BREAK.id, "started"),
                                                              (BREAK.id, "completed")]
    brk = [m.log_time_ns for m in rec.messages([Topic.STEPS]) if m.data["kind"] == "break"]
    assert brk[1] - brk[0] >= 300 * 10**9  # the break lasts its duration on the timeline
    plan = next(rec.messages([Topic.PLAN])).data
    assert [s["id"] for s in plan["steps"]] == [s.id for s in PLAN.steps]
    config = rec.config()
    assert config["yaml"] == CONFIG_YAML and config["config"]["cost"]["legs"] == "trained"


def test_pandas_friendly_forms(folder: ParticipantFolder) -> None:
    full_session(folder)
    trial = load_trial(folder, STEPS[0].id)
    columns = trial.to_dict()
    assert set(columns) == {*SAMPLE_COLUMNS, "log_time_ns"}
    assert all(v.ndim == 1 and len(v) == len(trial) for v in columns.values())
    assert np.array_equal(columns["angle_right_knee"], trial.angle[:, 1, 1])
    records = trial.to_records()
    assert records.shape == (len(trial),) and records["torque_left_hip"][5] == trial.torque[5, 0, 0]


def test_attempts_across_sessions(folder: ParticipantFolder) -> None:
    step = STEPS[0]
    with new_recorder(folder, 1) as r:  # Ctrl-C mid-trial: the engine journals the abort
        s = Session(r)
        partial = s.trial(step, 7, [100], complete=False)
        s.emit("trial_aborted", step=step.id, day=1, attempt=1, reason="operator stop")
        s.emit("session_interrupted", day=1, reason="SIGINT")
    with new_recorder(folder, 2) as r:
        s = Session(r)
        s.seq = 10
        done = s.trial(step, 8, [100], attempt=2)
    assert [p.name for p in list_recordings(folder)] == ["d1-session01.mcap",
                                                         "d1-session02.mcap"]
    trial = load_trial(folder, step.id)
    assert trial.attempt == 2 and trial.complete and np.array_equal(trial.angle, done.angle)
    aborted = load_trial(folder, step.id, attempt=1)
    assert aborted.status == "aborted" and not aborted.complete
    assert aborted.reason == "operator stop" and aborted.damping is None
    assert np.array_equal(aborted.angle, partial.angle)
    with pytest.raises(RecordingNotFound):
        load_trial(folder, STEPS[2].id)


def test_close_is_idempotent_and_never_overwrites(folder: ParticipantFolder) -> None:
    r = new_recorder(folder)
    r.close()
    r.close()
    assert r.closed and Recording(r.path).complete
    again = new_recorder(folder)  # same session name: a sibling file, not an overwrite
    again.close()
    assert again.path.name == "d1-session01.1.mcap" and r.path.exists()


def test_truncation_anywhere_keeps_completed_trials(folder: ParticipantFolder) -> None:
    """A kill can stop the file at any byte: cut a finished file at random places."""
    r = new_recorder(folder)
    s = Session(r)
    s.trial(STEPS[0], 1, [100])
    r._fh.flush()
    after_first = r.path.stat().st_size
    s.trial(STEPS[1], 2, [30], complete=False)
    r._writer.flush()
    data = r.path.read_bytes()  # data section only: what a kill leaves
    r.close()
    rng = random.Random(5)
    for cut in [after_first, len(data), *rng.sample(range(after_first, len(data)), 12)]:
        sub = ParticipantFolder(folder.root.parent / f"cut{cut}")
        sub.recordings.mkdir(parents=True)
        (sub.recordings / "d1-session01.mcap").write_bytes(data[:cut])
        assert not Recording(sub.recordings / "d1-session01.mcap").complete
        first = load_trial(sub, STEPS[0].id)
        assert first.complete and len(first) == 2000
        try:
            second = load_trial(sub, STEPS[1].id)
        except RecordingNotFound:
            continue  # cut before the second trial started
        assert second.status == "incomplete" and not second.complete
        assert np.all(np.diff(second.time_s) > 0)


CHILD = textwrap.dedent("""\
    import signal, sys, time
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if inherited ignored
    sys.path.insert(0, {tests!r})
    from pathlib import Path
    import numpy as np
    from test_recording import STEPS, Session, make_samples, new_recorder, split
    from hilo_protocol.storage.folder import ParticipantFolder

    def run(r):
        s = Session(r)
        for step in STEPS[:2]:
            s.trial(step, 1, [100])
            print("completed", step.id, flush=True)
        step = STEPS[2]
        s.emit("trial_started", step=step.id, day=1, phase="optimisation", attempt=1,
               stiffness=[[1.0, 1.0], [1.0, 1.0]])
        for block in split(make_samples(3, 20.0, np.ones((2, 2))), [10]):
            r.on_samples(step, block)
            print("recorded", float(block.time_s[-1]), flush=True)
            time.sleep({pause})
        print("done", flush=True)

    folder = ParticipantFolder(Path({root!r}))
    folder.create()
    if {interrupt}:
        with new_recorder(folder) as r:  # the session's way: closed on every way out
            run(r)
            time.sleep(60)  # until SIGINT arrives
    else:
        run(new_recorder(folder))
    """)


def _child(root: Path, pause: float = 0.002, interrupt: bool = False, **env: str
           ) -> subprocess.Popen[str]:
    code = CHILD.format(tests=str(REPO / "tests"), root=str(root), pause=pause,
                        interrupt=interrupt)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **env})


@pytest.mark.parametrize("kill_after", [3, 57, 140])
def test_sigkill_mid_trial_keeps_completed_trials(tmp_path: Path, kill_after: int) -> None:
    folder = ParticipantFolder(tmp_path / "S1")
    proc = _child(folder.root)
    completed, last = [], None
    assert proc.stdout is not None
    for line in proc.stdout:
        word, _, rest = line.strip().partition(" ")
        if word == "completed":
            completed.append(rest)
        elif word == "recorded":
            last = float(rest)
            if round(last * RATE) >= kill_after:
                proc.send_signal(signal.SIGKILL)
                break
    proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL and last is not None
    [path] = list_recordings(folder)
    assert not Recording(path).complete
    assert completed == [STEPS[0].id, STEPS[1].id]
    for step_id in completed:
        trial = load_trial(folder, step_id)
        assert trial.complete and len(trial) == 2000
    cut = load_trial(folder, STEPS[2].id)
    assert cut.status == "incomplete" and not cut.complete
    have = cut.time_s[-1] if len(cut) else -0.01
    assert have >= last - 1.0  # at most the last second of samples is lost
    # a streaming MCAP reader (what Foxglove uses for a file without summary) sees the
    # same samples, each its own message, and stops cleanly at the torn tail
    assert _streamed_samples(path) == 2 * 2000 + len(cut)


def _streamed_samples(path: Path) -> int:
    """``/joint_samples`` messages a linear mcap read finds before the first bad record."""
    channels, count = {}, 0
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels[record.channel_id] == \
                        "/joint_samples":
                    count += 1
        except Exception:  # the torn tail of a killed file
            pass
    return count


def test_kill_at_a_crash_point_right_after_a_chunk(tmp_path: Path) -> None:
    folder = ParticipantFolder(tmp_path / "S1")
    proc = _child(folder.root, pause=0.0, HILO_CRASH_AT="recorder.after_samples:45")
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    # 2 trials × 20 messages, then the 5th second of the third trial was the last written
    assert len(load_trial(folder, STEPS[1].id)) == 2000
    assert load_trial(folder, STEPS[2].id).time_s[-1] == pytest.approx(4.99)


def test_ctrl_c_finishes_the_file(tmp_path: Path) -> None:
    folder = ParticipantFolder(tmp_path / "S1")
    proc = _child(folder.root, pause=0.0, interrupt=True)
    assert proc.stdout is not None
    try:
        for line in proc.stdout:
            if line.startswith("done"):
                proc.send_signal(signal.SIGINT)
                break
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode != 0  # KeyboardInterrupt
    [path] = list_recordings(folder)
    assert Recording(path).complete  # summary and index written on the way out
    assert len(load_trial(folder, STEPS[2].id)) == 2000


def test_docs_describe_every_topic_and_field() -> None:
    from hilo_protocol.recording.joint_sample import FLOAT_FIELDS
    from hilo_protocol.recording.schemas import SampleEncoding, schema_for

    text = (REPO / "docs" / "recordings.md").read_text()
    for topic in Topic:
        assert f"`{topic}`" in text, topic
        if topic == Topic.JOINT_SAMPLES:
            names = [*FLOAT_FIELDS, "attempt", "step"]
        else:
            names = [n for e in SampleEncoding for n in schema_for(topic, e)["properties"]]
        for name in names:
            if name in FLOAT_FIELDS[2:] or name in SAMPLE_COLUMNS[2:]:
                name = name.rsplit("_", 2)[0]  # documented per quantity
            assert f"`{name}" in text, f"{topic}.{name} undocumented"


FORMAT_1 = REPO / "tests" / "fixtures" / "recording-v1" / "S1"


def test_reads_recordings_of_format_1(tmp_path: Path) -> None:
    """A recording of the release before (``/joints`` blocks, base64 columns) reads as
    before: samples bit for bit, attempts, costs; and after a kill (no summary)."""
    steps = [Step(f"d1/bout1/trial{t}", 1, StepKind.TRIAL, Phase.optimisation, 2.0, 0.5,
                  bout=1, trial=t, generation=1) for t in (1, 2)]
    [path] = list_recordings(FORMAT_1)
    assert Recording(path).config()["format_version"] == 1
    assert "/joints" in Recording(path).schemas()
    cut = tmp_path / "S1" / "recordings"
    cut.mkdir(parents=True)
    (cut / path.name).write_bytes(path.read_bytes()[:-200])  # a kill: no summary
    assert not Recording(cut / path.name).complete
    for source in (FORMAT_1, tmp_path / "S1"):
        for step, seed, attempt in ((steps[0], 0, 1), (steps[1], 2, 2)):
            trial = load_trial(source, step.id)
            want = make_samples(seed, 2.0, stiffness_of(step))
            assert trial.attempt == attempt and trial.complete and len(trial) == 200
            for name in ("time_s", "angle", "reference", "tracking_error", "torque", "phase"):
                assert np.array_equal(getattr(trial, name), getattr(want, name),
                                      equal_nan=True), name
            assert np.all(np.diff(trial.log_time_ns) == 10_000_000)
            assert trial.recompute_cost().total == trial.cost["total"]
        aborted = load_trial(source, steps[1].id, attempt=1)
        assert aborted.status == "aborted" and aborted.reason == "test abort"
        assert np.array_equal(aborted.angle, make_samples(1, 2.0, stiffness_of(steps[1])).angle)
        assert [m.data["step"] for m in iter_costs(source)] == [s.id for s in steps]
        [state] = [m.data for m in iter_optimizer_states(source)]
        assert state["generation"] == 1


LAYOUT = REPO / "docs" / "foxglove-layout.json"


def _layout_topics(node: Any) -> set[str]:
    """Every topic a Foxglove layout names (message paths start with ``/topic``)."""
    found: set[str] = set()
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("value", "topic", "topicPath", "messagePath") and isinstance(value, str) \
                    and value.startswith("/"):
                found.add(value.split(".")[0].split("{")[0])
            else:
                found |= _layout_topics(value)
    elif isinstance(node, list):
        for item in node:
            found |= _layout_topics(item)
    return found


def test_foxglove_layout_names_only_recorded_topics(folder: ParticipantFolder) -> None:
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout"} <= set(layout)
    assert "Plot" in {key.split("!")[0] for key in layout["configById"]}
    named = _layout_topics(layout["configById"])
    assert {"/joint_samples", "/costs", "/optimizer"} <= named
    full_session(folder)
    [path] = list_recordings(folder)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    recorded = {c.topic for c in summary.channels.values()}
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    assert named <= recorded, named - recorded
    assert all(counts.get(t, 0) > 0 for t in named), counts
    first: dict[str, Any] = {}
    for topic, _, m in ros2_messages(path, sorted(named)):
        first.setdefault(topic, m)
    for topic, name in _layout_fields(layout["configById"]):
        m = first[topic]
        assert hasattr(m, name) if topic == "/joint_samples" else name in m, (topic, name)

    def panels(node: Any) -> set[str]:
        return {node} if isinstance(node, str) else panels(node["first"]) | panels(
            node["second"])

    assert panels(layout["layout"]) == set(layout["configById"])  # each panel placed once


def _layout_fields(node: Any) -> set[tuple[str, str]]:
    """(topic, first field) of every message path of the layout."""
    found: set[tuple[str, str]] = set()
    if isinstance(node, dict):
        for value in node.values():
            found |= _layout_fields(value)
    elif isinstance(node, list):
        for item in node:
            found |= _layout_fields(item)
    elif isinstance(node, str) and node.startswith("/") and "." in node:
        topic, _, rest = node.partition(".")
        found.add((topic.split("{")[0], rest.split(".")[0].split("[")[0]))
    return found


@pytest.mark.parametrize("size", [0, 5, 8, 40])
def test_a_file_killed_at_birth_reads_as_empty(folder: ParticipantFolder, size: int) -> None:
    full_session(folder)
    [path] = list_recordings(folder)
    path.write_bytes(path.read_bytes()[:size])
    assert not Recording(path).complete
    assert list(iter_events(folder)) == []
    with pytest.raises(RecordingNotFound):
        load_trial(folder, STEPS[0].id)


def test_format_1_converts_to_samples_foxglove_plots(tmp_path: Path) -> None:
    """``python -m hilo_protocol.recording.convert``: a format-1 recording rewritten with
    a message per sample; the original untouched, the samples bit for bit."""
    source = tmp_path / "S1"
    (source / "recordings").mkdir(parents=True)
    [original] = list_recordings(FORMAT_1)
    copy = source / "recordings" / original.name
    copy.write_bytes(original.read_bytes())
    done = subprocess.run([sys.executable, "-m", "hilo_protocol.recording.convert",
                           str(source)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "600 samples" in done.stdout  # two completed attempts and an aborted one
    assert copy.read_bytes() == original.read_bytes()
    [converted] = list_recordings(source / "foxglove")
    assert Recording(converted).complete
    assert _streamed_samples(converted) == 600  # a streaming reader meets every channel first
    assert Recording(converted).config()["format_version"] == 2
    decoded = ros2_messages(converted, ["/joint_samples"])
    assert len(decoded) == 600 and all(type(m.angle_left_hip) is float for _, _, m in decoded)
    for step_id in ("d1/bout1/trial1", "d1/bout1/trial2"):
        old, new = load_trial(FORMAT_1, step_id), load_trial(source / "foxglove", step_id)
        assert new.complete and np.array_equal(new.log_time_ns, old.log_time_ns)
        for name in ("time_s", "angle", "reference", "tracking_error", "torque", "phase"):
            assert np.array_equal(getattr(new, name), getattr(old, name), equal_nan=True)
        assert new.recompute_cost().total == old.cost["total"]
    again = subprocess.run([sys.executable, "-m", "hilo_protocol.recording.convert",
                            str(source / "foxglove")], capture_output=True, text=True,
                           check=False)
    assert again.returncode == 0 and "nothing to convert" in again.stdout
    empty = subprocess.run([sys.executable, "-m", "hilo_protocol.recording.convert",
                            str(tmp_path / "nowhere")], capture_output=True, text=True,
                           check=False)
    assert empty.returncode == 2 and empty.stderr.count("\n") == 1


TS = REPO / "tests" / "ts"


@pytest.mark.skipif(shutil.which("node") is None or not (TS / "node_modules").is_dir(),
                    reason="needs node and `npm ci --prefix tests/ts` (.ci/run does it)")
def test_typescript_mcap_reader_gets_numbers(folder: ParticipantFolder) -> None:
    """The TypeScript MCAP reader Foxglove uses, with Foxglove's CDR reader: every field
    of ``/joint_samples`` a number (``step`` a string), one message per sample."""
    samples = full_session(folder)
    [path] = list_recordings(folder)
    done = subprocess.run(["node", str(TS / "read_recording.mjs"), str(path)],
                          capture_output=True, text=True, check=False, timeout=120)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["topics"]["/joint_samples"] == sum(len(b) for b in samples.values())
    assert out["samplesPerStep"] == {step: len(b) for step, b in samples.items()}
    from hilo_protocol.recording.joint_sample import FLOAT_FIELDS

    assert out["fieldTypes"] == {**{f: ["number"] for f in FLOAT_FIELDS},
                                 "attempt": ["number"], "step": ["string"]}
    first = out["firstSample"]
    assert first["angle_left_hip"] == samples[STEPS[0].id].angle[0, 0, 0]


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_sample_chunks_are_valid_mcap_in_every_compression(folder: ParticipantFolder,
                                                           compression: str) -> None:
    """The numpy-built chunks: CRCs, message indexes and statistics as mcap's own."""
    samples = full_session(folder, compression=compression)
    [path] = list_recordings(folder)
    total = sum(len(b) for b in samples.values())
    assert _streamed_samples(path) == total  # every chunk's CRC checked
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(
            summary.statistics.channel_message_counts.values())
        ids = {c.topic: c.id for c in summary.channels.values()}
        # every /joint_samples message is reachable through the chunk and message indexes
        times = [m.log_time for _, _, m in reader.iter_messages(["/joint_samples"],
                                                                log_time_order=True)]
    assert len(times) == total and times == sorted(times)
    assert summary.statistics.channel_message_counts[ids["/joint_samples"]] == total
    assert summary.statistics.message_start_time <= times[0]
    assert summary.statistics.message_end_time >= times[-1]
    assert {c.compression for c in summary.chunk_indexes} == {
        "" if compression == "none" else compression}


def test_a_channel_registered_late_comes_before_its_samples(tmp_path: Path) -> None:
    """A channel registered after the last message still precedes its first chunk."""
    from mcap.writer import CompressionType

    from hilo_protocol.recording import joint_sample
    from hilo_protocol.recording.bulk import BulkWriter

    path = tmp_path / "late.mcap"
    block = make_samples(1, 1.0, np.ones((2, 2)))
    with open(path, "wb") as fh:
        writer = BulkWriter(fh, compression=CompressionType.LZ4)
        writer.start()
        sid = writer.register_schema(joint_sample.SCHEMA_NAME, "ros2msg",
                                     joint_sample.DEFINITION.encode())
        channel = writer.register_channel("/joint_samples", "cdr", sid)
        writer.add_messages(channel, np.arange(len(block)) * 10_000_000,
                            joint_sample.encode_block(block, "s", 1, None))
        fh.flush()
        assert _streamed_samples(path) == len(block)  # before finish: no summary yet
        writer.finish()
    assert _streamed_samples(path) == len(block)


def test_a_killed_format_1_file_converts_as_far_as_it_reads(tmp_path: Path) -> None:
    from hilo_protocol.recording.convert import convert_file

    [original] = list_recordings(FORMAT_1)
    data = original.read_bytes()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(data[: len(data) * 2 // 3])  # mid-way through the second trial
    target = tmp_path / "out" / "S1" / "recordings" / "d1-session01.mcap"
    written = convert_file(killed, target)
    assert 200 <= written < 600
    assert Recording(target).complete
    first = load_trial(tmp_path / "out" / "S1", "d1/bout1/trial1")
    assert first.complete and np.array_equal(first.angle, load_trial(
        FORMAT_1, "d1/bout1/trial1").angle)


def test_the_session_pace_comes_from_the_environment() -> None:
    from hilo_protocol.errors import UserError
    from hilo_protocol.recording.writer import DEFAULT_PACE_S, PACE_ENV, pace_from_env

    assert pace_from_env({}) == DEFAULT_PACE_S == pace_from_env({PACE_ENV: " "})
    assert pace_from_env({PACE_ENV: "0"}) == 0.0
    assert pace_from_env({PACE_ENV: "2.5"}) == 2.5
    for bad in ("-1", "fast", "nan", "inf"):
        with pytest.raises(UserError, match=PACE_ENV):
            pace_from_env({PACE_ENV: bad})
