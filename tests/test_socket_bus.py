"""The socket pair between the host loop's process and the simulated firmware's process.

Like a CAN bus, it does not tell a node the other is gone; but the frames a node sent
before it closed must all still reach the other, in order, even after a send of the other
found it closed, or a reset was reported first — the host's last frame is its safe state
(CI runs: the disable waiting behind a reset was never read).
"""

from __future__ import annotations

import socket

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from hilo_protocol.drivers.can.socket_bus import SocketBus, decode, encode


def pair() -> tuple[SocketBus, SocketBus]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    return SocketBus(a), SocketBus(b)


def frame(arbitration_id: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def test_the_frames_sent_before_a_close_are_read_after_a_failed_send() -> None:
    host, device = pair()
    for i in range(3):
        host.send(frame(0x100 + i))
    host.shutdown()
    device.send(frame(0x200))  # the peer is closed: lost, and it says so
    assert device.unreachable and device.peer_closed and not device.drained
    got = [device.recv(0.5) for _ in range(3)]
    assert [m.arbitration_id for m in got if m is not None] == [0x100, 0x101, 0x102]
    assert device.recv(0.5) is None and device.drained
    assert device.recv(0.01) is None  # silent from then on
    device.shutdown()


def test_the_frames_sent_before_a_reset_are_read() -> None:
    """The host closes with frames of the device's unread (its loop had stopped reading):
    Linux reports a reset to the device first, and only then the host's last frames —
    which must be read, not taken for the end (CI: the firmware missed the disable)."""
    host, device = pair()
    device.send(frame(0x181))  # a joint state the host never reads
    for i in range(3):
        host.send(frame(0x200 + i))
    host.shutdown()
    got = []
    for _ in range(5):
        message = device.recv(0.5)
        if message is not None:
            got.append(message.arbitration_id)
    assert got == [0x200, 0x201, 0x202]
    assert device.drained and device.peer_closed
    device.shutdown()


def test_a_closed_peer_is_seen_once_its_frames_are_read() -> None:
    host, device = pair()
    host.send(frame(0x7))
    host.shutdown()
    assert not device.peer_closed  # nothing says so before the frames are read
    message = device.recv(0.5)
    assert message is not None and message.arbitration_id == 0x7
    assert device.recv(0.5) is None and device.peer_closed and device.drained
    device.shutdown()


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_a_frame_round_trips(arbitration_id: int, data: bytes) -> None:
    back = decode(encode(frame(arbitration_id, data)))
    assert (back.arbitration_id, bytes(back.data), back.dlc) == (arbitration_id, data,
                                                                  len(data))
