"""systemd notification protocol (sd_notify) without libsystemd.

One datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a
leading ``@`` names the abstract namespace). Outside systemd (no variable) every call is a no-op.
``$WATCHDOG_USEC`` gives the watchdog timeout; the runtime pings at half of it, and only from a
healthy control-loop tick, so a hung or unhealthy loop lets systemd restart the service.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier"]


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None):
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        usec = env.get("WATCHDOG_USEC")
        try:
            self.watchdog_s = int(usec) / 1e6 if usec else None
        except ValueError:
            self.watchdog_s = None
        self._sock: socket.socket | None = None
        self.sent: list[str] = []  # for diagnostics and tests

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def ping_interval_s(self) -> float | None:
        return None if self.watchdog_s is None else self.watchdog_s / 2.0

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` fields (``ready=1`` -> ``READY=1``); returns whether it was sent."""
        if not self.enabled:
            return False
        msg = "\n".join(f"{k.upper()}={v}" for k, v in fields.items())
        addr = self.address
        assert addr is not None  # enabled
        if addr.startswith("@"):
            addr = "\0" + addr[1:]
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg.encode(), addr)
        except OSError:
            return False
        self.sent.append(msg)
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify(ready=1, status=status) if status else self.notify(ready=1)

    def status(self, text: str) -> bool:
        return self.notify(status=text)

    def watchdog(self) -> bool:
        return self.notify(watchdog=1)

    def stopping(self) -> bool:
        return self.notify(stopping=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
