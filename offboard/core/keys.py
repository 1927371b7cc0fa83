"""MAVLink 2 signing keys: the key file, the signing state of a link, the messages accepted unsigned.

A key file holds exactly the 32 secret bytes of a MAVLink 2 signing key (SETUP_SIGNING.secret_key), nothing
else, readable by its owner only (mode 0600). :func:`load_key` refuses a file of another size, one it cannot
read, and one that its group or others may read or write (as ssh refuses a private key): a
:class:`KeyFileError` whose message is one line naming the file, never the key. No function here prints,
logs or returns the key in text.

The signing itself is pymavlink's (``MAVLink.signing``: SHA-256 over the packet, a 48-bit timestamp in 10 us
units since 2015-01-01 00:00 UTC, a link id, the replay window of the MAVLink 2 signing spec);
:func:`setup_signing` fills in its fields as pymavlink's ``mavutil.setup_signing`` does. Both the app's link
and the simulator's links use it (the simulator may import only the core).
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamp's origin
MSG_ID_HEARTBEAT, MSG_ID_RADIO_STATUS = 0, 109
# The messages a keyed receiver still accepts unsigned, as PX4 (mavlink_sign_control.cpp: HEARTBEAT for link
# discovery, RADIO_STATUS from radios that cannot sign) and ArduPilot (GCS_Signing.cpp: RADIO_STATUS) do.
UNSIGNED_OK = frozenset({MSG_ID_HEARTBEAT, MSG_ID_RADIO_STATUS})


MAVLINK2_MAGIC, IFLAG_SIGNED = 0xFD, 0x01  # a MAVLink 2 packet's first byte; incompat_flags bit of a signed one


def is_signed_packet(data: bytes | bytearray) -> bool:
    """Does ``data`` start with a MAVLink 2 header that says the packet is signed (checked or not)?"""
    return len(data) > 2 and data[0] == MAVLINK2_MAGIC and bool(data[2] & IFLAG_SIGNED)


def bad_data_reason(reason: str, data: bytes | bytearray) -> str:
    """The counter name of a pymavlink BAD_DATA ``reason`` about packet ``data``, the same on the app's link and the
    sim's (at most 10 characters: the sim reports its counters as NAMED_VALUE_INT names)."""
    if reason == "Bad prefix":
        return "bad_prefix"
    if "CRC" in reason:
        return "bad_crc"
    if "signature" in reason:  # pymavlink says "Invalid signature" of both: the header's flag tells them apart
        return "bad_sign" if is_signed_packet(data) else "unsigned"
    return "malformed"  # a length, flags or payload that does not decode


class KeyFileError(ValueError):
    """A key file that cannot be used; the message (one line) names the file and why, never the key."""


class SigningState(Protocol):
    """The fields of pymavlink's ``MAVLinkSigning`` (``mav.signing``) that signing uses."""

    secret_key: bytes | None
    sign_outgoing: bool
    link_id: int
    timestamp: int
    allow_unsigned_callback: Callable[[Any, int], bool] | None
    stream_timestamps: dict[tuple[int, int, int], int]


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink 2 signing timestamp of a Unix time: 10 us units since 2015-01-01 (never before it)."""
    return int(max(unix_s - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def setup_signing(signing: SigningState, key: bytes, link_id: int, unix_s: float,
                  allow_unsigned: Callable[[Any, int], bool] | None = None) -> None:
    """Sign what the link sends with ``key`` and accept only packets signed with it (``allow_unsigned(mav,
    msg_id)`` may let some unsigned ones in). ``unix_s``: the wall clock now. The signing timestamp comes from the
    wall clock because the spec says so (it must grow across restarts, and a receiver refuses a new stream more
    than a minute behind its own clock); this is no control or estimation maths."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
    signing.secret_key = bytes(key)
    signing.sign_outgoing = True
    signing.link_id = link_id & 0xFF
    signing.timestamp = signing_timestamp(unix_s)
    signing.allow_unsigned_callback = allow_unsigned


def check_keeping_window(signing: SigningState, msgbuf: bytearray, src_system: int, src_component: int,
                         check: Callable[[bytearray, int, int], bool]) -> bool:
    """``check(msgbuf, src_system, src_component)`` (pymavlink's ``MAVLink.check_signature``), with the replay
    window put back as it was when the packet fails. pymavlink records a packet's timestamp for its (link id,
    system, component) stream before it compares the signature, so one forged packet with a far-future timestamp
    would make every later genuine packet of that stream look old (a one-packet denial of service)."""
    stream = (msgbuf[-13], src_system, src_component)  # the link id sits before the 6-byte timestamp
    before = signing.stream_timestamps.get(stream)
    if check(msgbuf, src_system, src_component):
        return True
    if before is None:
        signing.stream_timestamps.pop(stream, None)
    else:
        signing.stream_timestamps[stream] = before
    return False


def accept_unsigned_ok(_mav: Any, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback`` that lets :data:`UNSIGNED_OK` in unsigned (or wrongly signed)."""
    return msg_id in UNSIGNED_OK


def load_key(path: str | Path) -> bytes:
    """The 32 bytes of the key file at ``path`` (see the module docstring for what is refused)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"key file {p}: not a regular file")
        if os.name == "posix" and st.st_mode & 0o077:
            raise KeyFileError(f"key file {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read or write it; "
                               f"refused (chmod 600 {p})")
        data = os.read(fd, KEY_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot read it ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if len(data) != KEY_BYTES:
        size = f"{len(data)} bytes" if len(data) <= KEY_BYTES else f"more than {KEY_BYTES} bytes"
        raise KeyFileError(f"key file {p}: {size}, expected exactly {KEY_BYTES} (write one with `offboard keygen`)")
    return data


def write_key(path: str | Path, key: bytes | None = None, *, force: bool = False) -> None:
    """Write ``key`` (default: 32 fresh random bytes from ``secrets``) to ``path``, created with mode 0600; an
    existing file is refused unless ``force`` (then replaced, and its mode set to 0600)."""
    p = Path(path)
    data = secrets.token_bytes(KEY_BYTES) if key is None else key
    if len(data) != KEY_BYTES:
        raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(data)}")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"key file {p}: exists; refused (--force replaces it)") from None
    except OSError as exc:
        raise KeyFileError(f"key file {p}: cannot write it ({exc.strerror or exc})") from None
    try:
        os.fchmod(fd, 0o600)  # an existing file replaced with force keeps its mode otherwise
        os.write(fd, data)
    finally:
        os.close(fd)
