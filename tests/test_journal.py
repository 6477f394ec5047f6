"""The journal: durable appends, torn last lines, corruption detection; the lock."""

import json
import os
import subprocess
import sys

import pytest

from hilo_protocol.storage.atomic import atomic_write
from hilo_protocol.storage.journal import Journal, JournalCorrupt, encode_event, read_journal
from hilo_protocol.storage.lock import ParticipantLock, ParticipantLocked


def _write(journal_path, n=3):
    j = Journal(journal_path)
    for i in range(n):
        j.append("thing", value=i)
    j.close()


def test_round_trip(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    _write(path)
    events = read_journal(path).events
    assert [e["value"] for e in events] == [0, 1, 2]
    assert [e["seq"] for e in events] == [1, 2, 3]
    j = Journal(path)  # reopening continues the sequence
    assert j.append("more")["seq"] == 4
    j.close()


def test_torn_last_line_is_ignored_and_set_aside(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    _write(path)
    line = encode_event({"seq": 4, "event": "x"})
    with open(path, "ab") as fh:
        fh.write(line[: len(line) // 2])
    found = read_journal(path)
    assert len(found.events) == 3 and found.torn_tail
    j = Journal(path)
    assert j.append("after")["seq"] == 4
    j.close()
    assert [e["event"] for e in read_journal(path).events][-1] == "after"
    assert list(tmp_path.glob("journal.jsonl.torn-*"))


def test_altered_line_is_reported_with_its_number(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    _write(path)
    lines = path.read_bytes().split(b"\n")
    lines[1] = lines[1].replace(b'"value":1', b'"value":7')
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(JournalCorrupt, match="line 2: checksum mismatch"):
        read_journal(path)


def test_garbage_line_in_the_middle_is_corruption(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    _write(path)
    lines = path.read_bytes().split(b"\n")
    lines[0] = b"{not json"
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(JournalCorrupt, match="line 1: not valid JSON"):
        read_journal(path)


def test_missing_line_is_a_sequence_gap(tmp_path) -> None:
    path = tmp_path / "journal.jsonl"
    _write(path)
    lines = path.read_bytes().split(b"\n")
    del lines[1]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(JournalCorrupt, match="sequence number 3 where 2 was expected"):
        read_journal(path)


def test_atomic_write_replaces_whole(tmp_path) -> None:
    target = tmp_path / "state"
    atomic_write(target, b"one")
    atomic_write(target, b"two")
    assert target.read_bytes() == b"two"
    assert [p.name for p in tmp_path.iterdir()] == ["state"]


def test_lock_refuses_a_second_holder_and_names_the_first(tmp_path) -> None:
    with ParticipantLock(tmp_path), pytest.raises(ParticipantLocked,
                                                  match=f"process {os.getpid()}"):
        ParticipantLock(tmp_path).acquire()
    with ParticipantLock(tmp_path):  # released: can be taken again
        pass


def test_stale_lock_of_a_killed_process_is_taken_over(tmp_path) -> None:
    code = (f"import sys, os, signal; sys.path.insert(0, {os.getcwd()!r});"
            "from hilo_protocol.storage.lock import ParticipantLock;"
            f"ParticipantLock({str(tmp_path)!r}).acquire(); os.kill(os.getpid(), signal.SIGKILL)")
    proc = subprocess.run([sys.executable, "-c", code], check=False)
    assert proc.returncode == -9
    holder = json.loads((tmp_path / ".lock").read_text())
    lock = ParticipantLock(tmp_path)
    lock.acquire()
    assert lock.previous_holder == holder
    lock.release()


def test_a_stop_signal_during_a_critical_section_is_handled_after_it() -> None:
    import os
    import signal

    from hilo_protocol.storage.atomic import critical_section

    seen: list[str] = []

    def stop(signum: int, frame: object) -> None:
        seen.append("handler")
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, stop)
    try:
        with pytest.raises(KeyboardInterrupt), critical_section():
            os.kill(os.getpid(), signal.SIGINT)
            sum(range(10_000))  # bytecode boundaries where a handler could run
            seen.append("write whole")
        assert seen == ["write whole", "handler"]
        assert signal.getsignal(signal.SIGINT) is stop
    finally:
        signal.signal(signal.SIGINT, previous)
