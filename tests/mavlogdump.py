"""A run folder's tlog read the way mavlogdump reads it: pymavlink's own reader, for the tests that check a tlog
opens in the tools users have."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil


def read_tlog(path: str | Path) -> list[tuple[float, int, Any]]:
    """``[(t_wall, link, msg)]`` of a tlog: pymavlink's stamp and direction bits (its ``_timestamp`` and ``_link``,
    which mavlogdump prints) and the message."""
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    out = []
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            out.append((msg._timestamp, getattr(msg, "_link", 0), msg))
    finally:
        conn.close()
    return out
