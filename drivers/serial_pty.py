"""Pseudo-terminal helpers for the in-package serial fakes.

A fake device owns the *master* side of a pty and the driver opens the *slave* path with pyserial,
exactly as it opens a USB serial adapter. A udev rule gives the real device a stable name
(``/dev/rplidar``); :func:`atomic_symlink` gives the fake the same kind of name, so a driver that
reconnects to a configured path finds a re-created fake the way it finds a re-plugged device.
"""

from __future__ import annotations

import os
import tty

__all__ = ["open_raw_pty", "atomic_symlink", "remove_symlink"]


def open_raw_pty() -> tuple[int, int, str]:
    """Open a pty pair in raw mode.

    Returns ``(master_fd, slave_fd, slave_path)``. The master is non-blocking. The caller keeps
    ``slave_fd`` open while the "device" is connected: the line discipline then stays raw and the
    master does not see EIO while the driver closes and reopens the slave.
    """
    master_fd, slave_fd = os.openpty()
    tty.setraw(slave_fd)  # no echo, no CR/LF translation, 8-bit clean, before any byte flows
    os.set_blocking(master_fd, False)
    return master_fd, slave_fd, os.ttyname(slave_fd)


def atomic_symlink(target: str, link_path: str) -> None:
    """Point ``link_path`` at ``target``, replacing an existing link atomically."""
    tmp = f"{link_path}.tmp{os.getpid()}"
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    os.symlink(target, tmp)
    os.replace(tmp, link_path)


def remove_symlink(link_path: str) -> None:
    """Remove ``link_path`` if it is a symlink (a real file there is left alone)."""
    try:
        if os.path.islink(link_path):
            os.unlink(link_path)
    except FileNotFoundError:
        pass
