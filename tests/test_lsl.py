"""The session on Lab Streaming Layer (docs/lsl.md): markers, samples, the clock mapping.

The streams are read as a lab's recorder reads them: pylsl inlets in this process,
resolved on loopback, while the real CLI runs a ``protocol=quick`` day in another. LSL's
resolution is kept on this machine by an ``lsl_api.cfg`` named in ``LSLAPICFG`` (the
same file docs/lsl.md gives labs whose network blocks multicast). Each run streams as a
virtual participant of its own seed, so no other stream on the machine is mistaken for
it.
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from hilo_protocol.engine.session import run_session
from hilo_protocol.errors import UserError
from hilo_protocol.lsl import CHANNELS, stream_names
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal
from tests.conftest import CLI, Run
from tests.test_engine import app_for

pylsl = pytest.importorskip("pylsl", reason="the 'lsl' extra (pylsl) is not installed")

#: Resolution on this machine only, and no IPv6 (a sandbox may have neither multicast nor it).
LSL_API_CFG = """\
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
[lab]
KnownPeers = {127.0.0.1}
"""
#: How far a marker's time, mapped onto wall time, may lie outside its journal second.
TOLERANCE_S = 0.010


@pytest.fixture(scope="module")
def lsl_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """LSLAPICFG for the CLI and for this process (set before its first LSL call)."""
    cfg = tmp_path_factory.mktemp("lsl") / "lsl_api.cfg"
    cfg.write_text(LSL_API_CFG)
    before = os.environ.get("LSLAPICFG")
    os.environ["LSLAPICFG"] = str(cfg)
    yield {"LSLAPICFG": str(cfg)}
    if before is None:
        os.environ.pop("LSLAPICFG", None)
    else:
        os.environ["LSLAPICFG"] = before


class Reader:
    """An inlet pulled on its own thread until told to stop and its stream is drained."""

    def __init__(self, info: pylsl.StreamInfo, buffer_s: int) -> None:
        self.inlet = pylsl.StreamInlet(info, max_buflen=buffer_s)
        self.inlet.open_stream(timeout=30)
        self.info = self.inlet.info(timeout=30)
        self.values: list = []
        self.stamps: list[float] = []
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._pull, daemon=True)
        self.thread.start()

    def _pull(self) -> None:
        quiet_since = None
        while True:
            chunk, stamps = self.inlet.pull_chunk(timeout=0.2, max_samples=4096)
            if stamps:
                self.values.extend(chunk)
                self.stamps.extend(stamps)
                quiet_since = None
            elif self.done.is_set():  # the session ended: drain until 2 s of silence
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > 2:
                    return

    def finish(self) -> None:
        self.done.set()
        self.thread.join(timeout=120)


def resolve(source_id: str) -> pylsl.StreamInfo:
    found = pylsl.resolve_byprop("source_id", source_id, minimum=1, timeout=60)
    assert found, f"no LSL stream {source_id} resolved within 60 s"
    return found[0]


def run_streamed(cli: CLI, env: dict[str, str], *args: str, samples: bool = True
                 ) -> tuple[Run, str, Reader, Reader | None]:
    """Run a quick day of a fresh virtual participant with LSL on; read its streams."""
    seed = random.randrange(10_000, 10**9)
    pid = f"V{seed}"
    proc = cli.popen("+participant=virtual", f"participant.seed={seed}", "protocol=quick",
                     "lsl.enabled=true", f"lsl.samples={str(samples).lower()}",
                     "lsl.wait_s=120", *args, **env)
    try:
        markers = Reader(resolve(stream_names("quick", pid, "markers")[1]), 360)
        stream = None
        if samples:
            stream = Reader(resolve(stream_names("quick", pid, "samples")[1]), 3600)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for reader in (markers, stream):
        if reader is not None:
            reader.finish()
    return Run(proc.returncode, out, err), pid, markers, stream


def journal_second(event: dict) -> float:
    return datetime.strptime(event["time"], "%Y-%m-%dT%H:%M:%S%z").timestamp()


@pytest.mark.slow
def test_every_journal_event_is_a_marker_in_order_on_the_journal_clock(
        cli: CLI, lsl_env: dict[str, str]) -> None:
    run, pid, markers, _samples = run_streamed(cli, lsl_env)
    assert run.returncode == 0, run.stderr
    events = read_journal(cli.participant(pid, "quick") / "journal.jsonl").events
    received = [json.loads(m[0]) for m in markers.values]
    assert received == [{k: v for k, v in e.items() if k != "crc"} for e in events]
    names = [e["event"] for e in received]
    assert names[:2] == [EventName.session_started, EventName.lsl_clock_mapped]
    assert names[-1] == EventName.session_ended
    assert names.count(EventName.trial_started) == names.count(EventName.trial_completed) == 20

    mapping, at_end = [e for e in events if e["event"] == EventName.lsl_clock_mapped]
    assert names[-2] == EventName.lsl_clock_mapped
    assert at_end["lsl_clock"] > mapping["lsl_clock"]
    assert [s["source_id"] for s in mapping["streams"]] == [
        stream_names("quick", pid, kind)[1] for kind in ("markers", "samples")]
    stamps = np.asarray(markers.stamps)
    assert np.all(np.diff(stamps) >= 0)  # in journal order on LSL's clock too
    wall = mapping["wall_time"] + (stamps - mapping["lsl_clock"])
    second = np.array([journal_second(e) for e in events])
    # the journal's time is to the second: each marker falls in its event's second
    tolerance = TOLERANCE_S + mapping["uncertainty_s"]
    assert np.all(wall >= second - tolerance), (wall - second).min()
    assert np.all(wall < second + 1 + tolerance), (wall - second).max()
    drift = (at_end["wall_time"] - mapping["wall_time"]) - (at_end["lsl_clock"]
                                                            - mapping["lsl_clock"])
    print(f"{len(stamps)} markers; mapped − journal second: {(wall - second).min():.4f} … "
          f"{(wall - second).max():.4f} s; clock pair ±{mapping['uncertainty_s'] * 1e6:.1f} "
          f"µs; wall − LSL drift over the session {drift * 1e6:.1f} µs")


@pytest.mark.slow
def test_the_samples_stream_carries_every_sample_of_every_trial(
        cli: CLI, lsl_env: dict[str, str]) -> None:
    run, pid, _markers, samples = run_streamed(cli, lsl_env, "record=false")
    assert run.returncode == 0, run.stderr
    assert samples is not None
    events = read_journal(cli.participant(pid, "quick") / "journal.jsonl").events
    expected = sum(e["n_samples"] for e in events if e["event"] == EventName.trial_completed)
    values = np.asarray(samples.values, dtype=np.float64)
    print(f"{len(values)} samples received of {expected}")
    assert len(values) == expected

    info = samples.info
    assert info.channel_count() == len(CHANNELS) and info.nominal_srate() == 100
    channel = info.desc().child("channels").child("channel")
    labels, units = [], []
    while not channel.empty():
        labels.append(channel.child_value("label"))
        units.append(channel.child_value("unit"))
        channel = channel.next_sibling()
    assert labels == [c.label for c in CHANNELS]
    assert units[labels.index("angle_right_knee")] == "rad"
    assert units[labels.index("torque_left_hip")] == "Nm"
    assert info.desc().child("hilo").child_value("participant") == pid

    # each trial: time_s runs 0, 0.01, …; its LSL stamps follow it 1:1 from its anchor
    time_s, stamps = values[:, 0], np.asarray(samples.stamps)
    starts = np.flatnonzero(np.diff(time_s) < 0) + 1
    assert len(starts) == 20 - 1
    for part_t, part_stamp in zip(np.split(time_s, starts), np.split(stamps, starts),
                                  strict=True):
        assert part_t[0] == pytest.approx(0.01, abs=0.011)
        offsets = part_stamp - part_t
        assert np.ptp(offsets) < 1e-4  # float32 time_s: 20 s to ~1 µs


def test_without_pylsl_the_run_names_the_extra(cli: CLI, tmp_path: Path) -> None:
    hide = tmp_path / "hide" / "pylsl"
    hide.mkdir(parents=True)
    (hide / "__init__.py").write_text(
        "raise ModuleNotFoundError('No module named pylsl (hidden by the test)')\n")
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path / "hide"),
                                          os.environ.get("PYTHONPATH", "")])}
    run = cli.run("+participant=S1", "protocol=quick", "lsl.enabled=true", **env)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert 'lsl.enabled=true needs the \'lsl\' extra (missing: pylsl)' in run.stderr
    assert 'pip install "hilo-protocol[lsl]"' in run.stderr
    assert not cli.data.exists()


@pytest.mark.parametrize(("override", "needle"), [
    ("lsl.marker=1", "unknown key lsl.marker (lsl has: enabled, samples, wait_s)"),
    ("lsl.wait_s=-1", "invalid config: lsl.wait_s must be between 0"),
    ("lsl.wait_s=inf", "lsl.wait_s must be a finite number"),
    ("lsl.samples=often", "lsl.samples"),
])
def test_a_bad_lsl_key_is_one_line(cli: CLI, override: str, needle: str) -> None:
    run = cli.run("+participant=S1", "protocol=quick", override)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert needle in run.stderr, run.stderr
    assert not cli.data.exists()


def test_no_recorder_within_wait_s_is_a_warning_and_the_day_runs(cli: CLI) -> None:
    """Without a lab's lsl_api.cfg, liblsl's own INFO lines stay out of the log too."""
    run = cli.run("+participant=virtual", f"participant.seed={random.randrange(10**9)}",
                  "protocol=quick", "lsl.enabled=true", "lsl.wait_s=0.5", "record=false",
                  LSLAPICFG="")
    assert run.returncode == 0, run.stderr
    assert "LSL: waiting up to 0.5 s for a recorder on hilo quick V" in run.stderr
    assert "markers after 0.5 s; the session starts anyway" in run.stderr
    assert "INFO|" not in run.stderr, run.stderr  # liblsl's log lines: "... INFO| ..."


def test_ctrl_c_while_waiting_for_a_recorder_journals_nothing(
        cli: CLI, lsl_env: dict[str, str]) -> None:
    proc = cli.popen("+participant=S1", "protocol=quick", "lsl.enabled=true",
                     "lsl.wait_s=600", **lsl_env)
    lines: list[str] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        lines.append(line)
        if "LSL: waiting up to 600 s" in line:
            proc.send_signal(signal.SIGINT)
            break
    try:
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, "".join(lines) + err
    assert "Traceback" not in err
    assert "stopped (SIGINT) before the session started; nothing written" in err
    assert not cli.data.exists()


def test_a_failing_outlet_is_detached_and_journaled_the_day_goes_on(
        tmp_path: Path, lsl_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    """liblsl raising in a push: ``observer_failed`` names the LSL outlet, the day ends."""
    pushes = []

    def push_chunk(self: pylsl.StreamOutlet, x: object, timestamp: object = 0.0,
                   pushthrough: bool = True) -> None:
        pushes.append(1)
        if len(pushes) == 3:
            raise RuntimeError("liblsl: the outlet's buffer could not be allocated")

    monkeypatch.setattr(pylsl.StreamOutlet, "push_chunk", push_chunk)
    app = app_for(tmp_path, "device.driver=sim", "record=false", "lsl.enabled=true",
                  "lsl.samples=true")
    assert run_session(app) == 0
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    failed = [e for e in events if e["event"] == EventName.observer_failed]
    assert [(e["observer"], e["hook"], e["error"]) for e in failed] == [
        ("LSL outlet", "on_samples", "RuntimeError")]
    assert events[-1]["event"] == EventName.session_ended
    assert len(pushes) == 3  # detached: told nothing more


def test_an_outlet_liblsl_cannot_open_is_one_line_and_writes_nothing(
        tmp_path: Path, lsl_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: pylsl.StreamOutlet, *args: object, **kwargs: object) -> None:
        raise RuntimeError("could not instantiate stream outlet")

    monkeypatch.setattr(pylsl.StreamOutlet, "__init__", refuse)
    monkeypatch.setattr(pylsl.StreamOutlet, "__del__", lambda self: None)
    app = app_for(tmp_path, "device.driver=sim", "lsl.enabled=true")
    with pytest.raises(UserError, match=r"lsl.enabled=true: the LSL outlets could not be "
                                        r"opened \(RuntimeError: could not instantiate"):
        run_session(app)
    assert not (tmp_path / "quick").exists()
