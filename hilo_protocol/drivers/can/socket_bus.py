"""A CAN bus between two processes: python-can's ``BusABC`` over a Unix socket pair.

python-can's ``virtual`` bus lives inside one process; when the host loop runs in a
process of its own (docs/can.md §10) and the simulated firmware in another, their frames
cross over a ``SOCK_SEQPACKET`` socket pair instead — one packet per frame, in order,
never merged. Like a CAN bus it does not tell a node the other is gone: a peer that
closed (or was killed) only makes this end silent (:attr:`SocketBus.peer_closed`), and
the node's own timeouts decide what that means.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from typing import Any

import can

#: One frame: the time it went on the bus (``time.time()``, as an interface's hardware
#: timestamp), id, flags, dlc, data (up to CAN FD's 64 bytes).
FRAME = struct.Struct("<dIBB64s")
_EXTENDED, _ERROR, _REMOTE, _FD = 1, 2, 4, 8


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """Two connected ends (host, device)."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def encode(msg: can.Message) -> bytes:
    """A frame as one packet."""
    flags = ((_EXTENDED if msg.is_extended_id else 0) | (_ERROR if msg.is_error_frame else 0)
             | (_REMOTE if msg.is_remote_frame else 0) | (_FD if msg.is_fd else 0))
    return FRAME.pack(time.time(), msg.arbitration_id, flags, msg.dlc, bytes(msg.data))


def decode(packet: bytes) -> can.Message:
    """A packet as a frame, timestamped when it went on the bus."""
    stamp, fid, flags, dlc, data = FRAME.unpack(packet)
    return can.Message(timestamp=stamp, arbitration_id=fid,
                       is_extended_id=bool(flags & _EXTENDED),
                       is_error_frame=bool(flags & _ERROR), is_remote_frame=bool(flags & _REMOTE),
                       is_fd=bool(flags & _FD), dlc=dlc, data=data[:dlc])


class SocketBus(can.BusABC):
    """One end of a :func:`socket_pair` as a python-can bus."""

    def __init__(self, sock: socket.socket, channel: Any = "hilo-socket-pair",
                 drop_when_full: bool = False, **kwargs: Any) -> None:
        """``drop_when_full``: a frame the other node has no room for is lost (counted in
        :attr:`overflowed`), as a frame nobody receives — the device's side, which
        starts talking before the host listens; else :class:`can.CanError`."""
        self.sock = sock
        self.sock.setblocking(False)
        #: The other end is closed and everything it sent before has been read.
        self.drained = False
        #: A send found the other end closed (its last frames may still wait to be read).
        self.unreachable = False
        self.drop_when_full = drop_when_full
        self.overflowed = 0
        self.channel_info = str(channel)
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame; :class:`can.CanError` if it cannot leave within ``timeout``.

        With the other node gone the frame is lost, as on a bus nobody listens to."""
        if self.peer_closed:
            return
        packet = encode(msg)
        try:
            try:
                self.sock.send(packet)
                return
            except BlockingIOError:
                if self.drop_when_full:
                    self.overflowed += 1
                    return
                _, ready, _ = select.select([], [self.sock], [], timeout or 0.0)
                if not ready:
                    raise can.CanError("socket bus: send buffer full") from None
                self.sock.send(packet)
        except (BrokenPipeError, ConnectionResetError):
            self.unreachable = True
        except BlockingIOError:
            raise can.CanError("socket bus: send buffer full") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.drained:
            if timeout:
                time.sleep(timeout)  # as silent as a bus with nobody on it
            return None, False
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            return None, False
        try:
            packet = self.sock.recv(FRAME.size)
        except BlockingIOError:
            return None, False
        except ConnectionResetError:
            # The other end closed with frames of ours unread. Linux reports that once,
            # *before* the frames it had sent us (its last safe state): they follow.
            self.unreachable = True
            try:
                packet = self.sock.recv(FRAME.size)
            except BlockingIOError:
                return None, False
            except OSError:
                packet = b""
        except OSError:
            packet = b""
        if not packet:
            self.drained = True
            return None, False
        return decode(packet), False

    @property
    def peer_closed(self) -> bool:
        """The other node is gone (a send failed, or its end is closed and read to the end).

        A failed send does not stop the reading: the frames the other node sent before it
        closed (the host's last safe state) are still received, in order, until the end."""
        return self.drained or self.unreachable

    def shutdown(self) -> None:
        """Close this end."""
        super().shutdown()
        self.sock.close()
