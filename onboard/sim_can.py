"""The real-time simulator's CAN cable between the robot's process and the world's.

python-can's ``virtual`` interface connects buses of one process only, and the simulator's world
(:mod:`onboard.sim_world`) runs in its own. Of python-can's interfaces that cross processes without
hardware or root, ``udp_multicast`` needs msgpack (no dependency of this package), puts the frames on
the local network segment (hop limit 1 still leaves the host) and shares its group and port with every
other simulator running at the same time; ``serial`` blocks for its timeout in every receive (the
actuator polls without waiting) and fails on a frame read in two parts; ``socketcan`` needs a vcan
device, which only root creates. So this is a python-can bus (:class:`can.BusABC`, what the actuator
and the fake ECU take) over a pair of Unix datagram sockets in the run's private folder: one datagram
per frame, in Linux SocketCAN's ``struct can_frame`` layout (the identifier with its EFF, RTR and ERR
flags, the length, the 8 data bytes), so the VESC's frames cross byte for byte as on ``can0``, and
nothing outside the host (or another run) can reach it. Like a socketcan bus whose peer is gone, a
send to a world that has exited raises :class:`can.CanOperationError`.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time

import can

__all__ = ["SimCanBus", "FRAME"]

#: ``struct can_frame``: can_id (with the EFF/RTR/ERR flags), len, 3 padding bytes, data[8].
FRAME = struct.Struct("=IB3x8s")
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000


class SimCanBus(can.BusABC):
    """One end of the cable: receives on ``channel`` (a socket path it binds), sends to ``peer``.

    Args:
        channel: this end's socket path (created; removed by :meth:`shutdown`).
        peer: the other end's socket path.
    """

    def __init__(self, channel: str, peer: str):
        if len(os.fsencode(channel)) >= 108 or len(os.fsencode(peer)) >= 108:
            raise can.CanInitializationError(f"socket path too long (a Unix socket's is < 108 bytes): {channel}, {peer}")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(channel)
        self._sock.setblocking(False)
        self._path, self._peer = channel, peer
        self.channel_info = f"simulator CAN cable {channel} -> {peer}"
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.dlc > 8 or len(msg.data) > 8:
            raise can.CanOperationError(f"a classic CAN frame carries at most 8 bytes (got {len(msg.data)})")
        can_id = msg.arbitration_id | (_EFF if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0) | (_ERR if msg.is_error_frame else 0)
        frame = FRAME.pack(can_id, msg.dlc, bytes(msg.data).ljust(8, b"\0"))
        try:
            self._sock.sendto(frame, self._peer)
        except BlockingIOError as exc:  # the peer's queue is full (socketcan: ENOBUFS)
            raise can.CanOperationError("the simulator's CAN peer does not read (queue full)") from exc
        except OSError as exc:  # the peer is gone: no socket at its path, or refused
            raise can.CanOperationError(f"the simulator's CAN peer is gone: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            data = self._sock.recv(FRAME.size)
        except BlockingIOError:
            if timeout == 0 or not select.select([self._sock], [], [], timeout)[0]:
                return None, False
            data = self._sock.recv(FRAME.size)
        except OSError as exc:
            raise can.CanOperationError(f"the simulator's CAN receive failed: {exc}") from exc
        if len(data) != FRAME.size:
            raise can.CanOperationError(f"a {len(data)}-byte datagram on the simulator's CAN cable (a frame is {FRAME.size})")
        can_id, dlc, payload = FRAME.unpack(data)
        extended = bool(can_id & _EFF)
        msg = can.Message(timestamp=time.time(), arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
                          is_remote_frame=bool(can_id & _RTR), is_error_frame=bool(can_id & _ERR), dlc=dlc, data=payload[:dlc],
                          channel=self._path)
        return msg, False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
        try:
            os.unlink(self._path)
        except FileNotFoundError:
            pass
