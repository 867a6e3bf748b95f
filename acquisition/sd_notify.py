"""systemd's readiness protocol, sd_notify(3): a service of ``Type=notify`` tells the
service manager that it is ready by sending ``READY=1`` in a datagram to the Unix socket
named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). Standard
library only: no libsystemd."""
from __future__ import annotations

import os
import socket


def notify(state: str, environ=None) -> bool:
    """Send ``state`` (e.g. ``"READY=1\\nSTATUS=listening on can0"``) to the service manager;
    False when not run by one (no ``NOTIFY_SOCKET``) or when the socket is gone: readiness is
    a courtesy to systemd, never a reason for the logger to stop."""
    address = (os.environ if environ is None else environ).get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.connect(address)
            sock.sendall(state.encode("utf-8"))
    except OSError:
        return False
    return True
