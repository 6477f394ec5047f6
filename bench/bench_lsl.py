"""LSL: what the outlets cost a session, and how close a marker's time is to its event.

Runs day 1 of ``protocol=quick`` on the simulator (full speed, no recording) in this
process, alternately without LSL (the baseline) and with ``lsl.enabled=true
lsl.samples=true`` and a recorder of its own — two pylsl inlets pulled on threads, as
LabRecorder would — and prints the median wall time of each and their ratio. For the LSL
runs it also prints, per marker:

- **event → stamp**: from the moment the journal started writing the event (its time is
  read there, to the second) to the marker's LSL time stamp — the journal's fsync and
  telling the observers before the outlet;
- **stamp → received**: from the stamp to the inlet's pull (LSL's own transport, on
  loopback);

and whether every marker and sample arrived. ``--realtime`` runs instead one short day in
real time (four 3 s trials) and prints, per trial, how long after its ``trial_started``
marker its samples' anchor lies, and how long after its stamp each sample arrived.

    python bench/bench_lsl.py            # 5 runs of each
    python bench/bench_lsl.py --runs 3
    python bench/bench_lsl.py --markers-only   # lsl.samples=false
    python bench/bench_lsl.py --realtime
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pylsl
from hydra import compose, initialize_config_dir

from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.engine.session import run_session
from hilo_protocol.lsl import stream_names
from hilo_protocol.resources import conf_dir
from hilo_protocol.storage import journal as journal_module
from hilo_protocol.storage.events import EventName
from hilo_protocol.storage.journal import read_journal

#: seq → LSL time at which Journal.append began writing that event (this process).
APPENDED: dict[int, float] = {}
_append = journal_module.Journal.append


def _timed_append(self: journal_module.Journal, event: str, **fields: object) -> dict:
    APPENDED[self.next_seq] = pylsl.local_clock()
    return _append(self, event, **fields)


journal_module.Journal.append = _timed_append  # type: ignore[method-assign]


def app_for(data: Path, seed: int, *overrides: str):
    register_shipped_groups()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=virtual", f"participant.seed={seed}",
                                           "protocol=quick", "record=false",
                                           f"data_dir={data}", *overrides])
    return validate(cfg, [])


class Recorder:
    """Inlets on the markers and samples of one participant, pulled on threads."""

    def __init__(self, pid: str, samples: bool = True) -> None:
        self.pid = pid
        self.markers: list[tuple[str, float, float]] = []  # (marker, stamp, received)
        self.samples = 0
        self.sample_times: list[tuple[float, float, float]] = []  # (time_s, stamp, received)
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._read, args=(kind,), daemon=True)
                        for kind in ("markers", "samples")[:2 if samples else 1]]
        for t in self.threads:
            t.start()

    def _read(self, kind: str) -> None:
        found = pylsl.resolve_byprop("source_id", stream_names("quick", self.pid, kind)[1],
                                     timeout=30)
        inlet = pylsl.StreamInlet(found[0], max_buflen=3600)
        inlet.open_stream(timeout=30)
        quiet = None
        while True:
            if kind == "markers":
                value, stamp = inlet.pull_sample(timeout=0.2)
                if stamp is not None:
                    self.markers.append((value[0], stamp, pylsl.local_clock()))
                got = stamp is not None
            else:
                chunk, stamps = inlet.pull_chunk(timeout=0.2, max_samples=4096)
                self.samples += len(stamps)
                now = pylsl.local_clock()
                self.sample_times += [(v[0], t, now) for v, t in zip(chunk, stamps, strict=True)]
                got = bool(stamps)
            if got:
                quiet = None
            elif self.stop.is_set():
                quiet = quiet or time.monotonic()
                if time.monotonic() - quiet > 1:
                    return

    def finish(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join()


#: A short real-time day: one bout of four 3 s trials (as tests/test_feedback.py's).
REALTIME = ["protocol.sequence=[optimisation]", "protocol.optimisation.bouts_per_day=1",
            "optimizer.popsize=4", "protocol.optimisation.discard_s=1",
            "protocol.optimisation.break_s=2", "protocol.optimisation.trial_s=3",
            "realtime=true", "lsl.enabled=true", "lsl.samples=true", "lsl.wait_s=30"]


def realtime() -> None:
    """One real-time day: each trial's anchor against its marker, the samples' delivery."""
    seed = random.randrange(10_000, 10**9)
    with tempfile.TemporaryDirectory() as tmp:
        app = app_for(Path(tmp), seed, *REALTIME)
        recorder = Recorder(f"V{seed}")
        assert run_session(app) == 0
        recorder.finish()
        events = read_journal(Path(tmp) / "quick" / f"V{seed}" / "journal.jsonl").events
    expected = sum(e["n_samples"] for e in events if e["event"] == EventName.trial_completed)
    starts = [stamp for text, stamp, _ in recorder.markers
              if json.loads(text)["event"] == EventName.trial_started]
    table = np.array(recorder.sample_times)
    trials = np.split(table, np.flatnonzero(np.diff(table[:, 0]) < 0) + 1)
    for number, (trial, start) in enumerate(zip(trials, starts, strict=True), start=1):
        anchor = trial[0, 1] - trial[0, 0]
        print(f"trial {number}: samples' anchor {(anchor - start) * 1e3:.1f} ms after its "
              f"trial_started marker, {len(trial)} samples")
    late = (table[:, 2] - table[:, 1]) * 1e3
    print(f"sample stamp → received: median {np.median(late):.0f} ms, max {late.max():.0f} ms"
          f" (blocks of device.options.block_s); {len(table)} of {expected} samples received")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--realtime", action="store_true")
    parser.add_argument("--markers-only", action="store_true", help="lsl.samples=false")
    args = parser.parse_args()
    if args.realtime:
        realtime()
        return
    base, lsl, delays, transit = [], [], [], []
    complete = True
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.runs):
            for with_lsl in (False, True):
                seed = random.randrange(10_000, 10**9)
                data = Path(tmp) / f"{run}-{with_lsl}"
                samples = str(not args.markers_only).lower()
                extra = ("lsl.enabled=true", f"lsl.samples={samples}", "lsl.wait_s=30") \
                    if with_lsl else ()
                app = app_for(data, seed, *extra)
                recorder = Recorder(f"V{seed}", not args.markers_only) if with_lsl else None
                APPENDED.clear()
                assert run_session(app) == 0
                # first event to last: without the wait for the recorder and the linger
                elapsed = max(APPENDED.values()) - min(APPENDED.values())
                if recorder is None:
                    base.append(elapsed)
                    continue
                recorder.finish()
                events = read_journal(data / "quick" / f"V{seed}" / "journal.jsonl").events
                lsl.append(elapsed)
                expected = sum(e["n_samples"] for e in events
                               if e["event"] == EventName.trial_completed)
                complete &= (len(recorder.markers) == len(events)
                             and recorder.samples == (0 if args.markers_only else expected))
                for (_m, stamp, received), event in zip(recorder.markers, events, strict=False):
                    delays.append(stamp - APPENDED[event["seq"]])
                    transit.append(received - stamp)
    d, t = np.array(delays) * 1e3, np.array(transit) * 1e3
    streams = "markers" if args.markers_only else "markers + samples"
    print(f"quick day 1, {args.runs} runs each: without LSL median {statistics.median(base):.2f} s,"
          f" with LSL ({streams}, a recorder reading) {statistics.median(lsl):.2f} s "
          "(first event to last), ratio "
          f"{statistics.median(lsl) / statistics.median(base):.2f}")
    print(f"event → stamp: median {np.median(d):.2f} ms, 99th percentile "
          f"{np.percentile(d, 99):.2f} ms, max {d.max():.2f} ms ({len(d)} markers)")
    print(f"stamp → received: median {np.median(t):.2f} ms, 99th percentile "
          f"{np.percentile(t, 99):.2f} ms, max {t.max():.2f} ms")
    print(f"every marker and sample received: {complete}")


if __name__ == "__main__":
    main()
