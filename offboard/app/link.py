"""An asyncio MAVLink 2 link: connection strings, encode/parse, heartbeat, recording.

Connection strings follow mavutil / MAVProxy:

- ``udpin:HOST:PORT`` (also ``udp:HOST:PORT``): bind and listen; replies go to the vehicle's last address,
  as mavutil does (PX4 SITL's offboard port 14540 is used this way by MAVSDK), but the peer moves only on a
  CRC-valid packet of a known message from the vehicle's system (``vehicle_sysid``): garbage, cut or unknown
  packets and packets of other systems (which the link drops on every transport) never re-target it
  (counted in :class:`LinkStats`);
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral local port and read the replies there;
- ``tcp:HOST:PORT``: connect as a client; ``tcpin:HOST:PORT``: accept one client at a time;
- a serial device: ``/dev/ttyUSB0``, ``/dev/ttyUSB0,57600`` (MAVProxy), ``/dev/ttyUSB0:57600`` or
  ``serial:/dev/ttyUSB0:57600``; raw 8N1 through termios, no pyserial needed.

Encoding and parsing are pymavlink's (``pymavlink.dialects.v20.ardupilotmega``, a superset of
``common``) through its public API: ``MAVLink.send`` and the ``<name>_send`` methods on the way out
(MAVLink 2), ``MAVLink.parse_buffer`` on the way in. So MAVLink 2 signing is pymavlink's too: with a key
(:meth:`MavLink.sign_with`, ``offboard.core.keys``) the link signs what it sends and hands on only packets
signed with that key; unsigned ones (``unsigned``) and wrongly signed or replayed ones (``bad_sign``) are
dropped and counted. Without a key, packets that arrive signed are counted in ``LinkStats.signed_rx``.
Bytes that do not parse (bad magic, bad CRC, bad signature, truncated
datagrams) are counted in :class:`LinkStats` (``dropped``, by reason) and skipped; nothing received can raise
out of the link.

A port the link must bind (``udpin``, ``tcpin``) that another socket holds is refused with a :class:`LinkError`
that names it: the UDP socket is bound without SO_REUSEADDR / SO_REUSEPORT, so a second flight on the same port
is told, never silently shares it.

Every packet, in and out, is handed to an optional recorder ``recorder(direction, packet, t_wall)``
with ``direction`` ``"in"`` or ``"out"`` and ``t_wall`` the Unix time in seconds (the I/O edge is the
one place where the wall clock is used).

With ``loopback_only`` (the default) the link refuses any host that is not a loopback address.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.core.keys import bad_data_reason, check_keeping_window, is_signed_packet, setup_signing

log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
DEFAULT_BAUD = 57600

Recorder = Callable[[str, bytes, float], None]


class Message(Protocol):
    """A pymavlink message object as the link hands it on: pymavlink's public getters, and the fields of the
    message's definition as attributes (``msg.time_boot_ms``; untyped, as pymavlink ships no type information)."""

    def get_type(self) -> str: ...
    def get_msgbuf(self) -> bytearray: ...
    def get_srcSystem(self) -> int: ...
    def get_srcComponent(self) -> int: ...
    def get_seq(self) -> int: ...
    def get_signed(self) -> bool: ...
    def __getattr__(self, name: str) -> Any: ...


Listener = Callable[[Message], None]


class LinkError(ValueError):
    """A connection string that cannot be used; the message names it."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "udpin", "udpout", "tcp", "tcpin" or "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_NET_KINDS = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_endpoint(url: str, *, loopback_only: bool = True, default_baud: int = DEFAULT_BAUD) -> Endpoint:
    """Parse a mavutil/MAVProxy connection string (see the module docstring)."""
    text = url.strip()
    if not text:
        raise LinkError("connection string is empty")
    head, sep, rest = text.partition(":")
    if sep and head.lower() in _NET_KINDS:
        kind = _NET_KINDS[head.lower()]
        host, sep2, port_text = rest.rpartition(":")
        if not sep2 or not host:
            raise LinkError(f"connection string {url!r}: expected {head}:HOST:PORT")
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]
        try:
            port = int(port_text)
        except ValueError:
            raise LinkError(f"connection string {url!r}: port {port_text!r} is not a number") from None
        if not 0 <= port <= 65535 or (port == 0 and kind in ("udpout", "tcp")):
            raise LinkError(f"connection string {url!r}: port {port} out of range")
        if loopback_only and not is_loopback(host):
            raise LinkError(f"connection string {url!r}: host {host!r} is not a loopback address; to reach a vehicle "
                            "on another host set loopback_only = false in the [link] table of the link config")
        return Endpoint(kind, host=host, port=port)
    if head.lower() == "serial" and sep:
        text = rest
    elif not text.startswith("/") and not text.upper().startswith("COM"):
        raise LinkError(
            f"connection string {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
            "tcpin:HOST:PORT or a serial device path"
        )
    device, baud = text, default_baud
    for separator in (",", ":"):
        if separator in text:
            device, _, baud_text = text.rpartition(separator)
            try:
                baud = int(baud_text)
            except ValueError:
                raise LinkError(f"connection string {url!r}: baud {baud_text!r} is not a number") from None
            break
    if baud not in _baud_constants():
        raise LinkError(f"connection string {url!r}: unsupported baud rate {baud}")
    return Endpoint("serial", device=device, baud=baud)


def _baud_constants() -> dict[int, int]:
    try:
        import termios
    except ImportError:  # pragma: no cover - not on POSIX
        return {}
    out = {}
    for name in dir(termios):
        if name.startswith("B") and name[1:].isdigit():
            out[int(name[1:])] = getattr(termios, name)
    return out


@dataclass
class LinkStats:
    rx_packets: int = 0
    tx_packets: int = 0
    rx_bytes: int = 0
    tx_bytes: int = 0
    bad_packets: int = 0  # runs of unparseable bytes / packets failing CRC or the signature check
    bad_bytes: int = 0
    rx_seq_lost: int = 0  # packets missing according to the senders' sequence numbers
    tx_errors: int = 0  # sends that the OS refused (peer gone, buffer full ...)
    by_type: dict[str, int] = field(default_factory=dict)
    # what was dropped (not dispatched, not recorded), by reason: "bad_prefix" (bytes that are no packet),
    # "bad_crc", "bad_sign" (a link with a key: a wrong signature or a replayed / too old timestamp),
    # "unsigned" (a link with a key: no signature), "malformed" (length, flags or payload), "truncated" (a
    # datagram cut inside a packet), "parser_error", "other_system" (a valid packet, but not from vehicle_sysid)
    dropped: dict[str, int] = field(default_factory=dict)
    peer_changes: int = 0  # udpin: times the peer moved (the first packet of the vehicle included)
    peer_refused: int = 0  # udpin: datagrams from another address that did not move the peer
    signed_rx: int = 0  # packets handed on that arrived signed (without a key: signed, but not checked)


class _Parser(mavlink.MAVLink):
    """pymavlink's parser, whose signature check leaves the replay window as it was when a packet fails it
    (``offboard.core.keys.check_keeping_window``)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        return check_keeping_window(self.signing, msgbuf, srcSystem, srcComponent, super().check_signature)


class _Wire:
    """The ``file`` pymavlink's MAVLink object writes into: forwards each packet to the link."""

    def __init__(self, link: MavLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._write_packet(bytes(buf))


class MavLink:
    """A MAVLink 2 endpoint on an asyncio loop.

    ``link.mav`` is a pymavlink ``MAVLink`` object: ``link.mav.command_long_send(...)`` and friends, or
    ``link.send(msg)`` for a message built elsewhere, encode and send at once (no queue: the packet is
    on the wire, or in the kernel's socket buffer, when the call returns).
    Received messages go to every listener (``add_listener``), synchronously, in arrival order, and to the
    recorder as they are dispatched. :meth:`hold` stops the dispatch after the current message (later ones
    are parsed, counted and buffered), :meth:`resume` dispatches the buffered ones in order until a listener
    holds again: a lockstep app holds an end-of-step marker without seeing what came after it.
    """

    def __init__(
        self,
        url: str | Endpoint,
        *,
        sysid: int = 1,
        compid: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        recorder: Recorder | None = None,
        heartbeat_hz: float = 1.0,
        loopback_only: bool = True,
        vehicle_sysid: int | None = None,
    ) -> None:
        self.endpoint = url if isinstance(url, Endpoint) else parse_endpoint(url, loopback_only=loopback_only)
        self.sysid, self.compid = sysid, compid
        # the system whose packets the link hands on and that may move a udpin peer (default: ours; a companion
        # shares the vehicle's); packets of other systems are dropped
        self.vehicle_sysid = sysid if vehicle_sysid is None else vehicle_sysid
        self.recorder = recorder
        self.heartbeat_hz = heartbeat_hz
        self.stats = LinkStats()
        self.mav = mavlink.MAVLink(_Wire(self), srcSystem=sysid, srcComponent=compid)
        self._parser = self._new_parser()
        self._listeners: list[Listener] = []
        self._last_seq: dict[tuple[int, int], int] = {}
        self._transport: asyncio.BaseTransport | None = None
        self._peer: tuple[str, int] | None = None  # where UDP packets go
        self._tasks: list[asyncio.Task[None]] = []
        self._serial_fd: int | None = None
        self._server: asyncio.Server | None = None
        self._closed = False
        self._held = False
        self._dispatching = False
        self._buffered: deque[Message] = deque()  # received while held, not yet dispatched
        self.connected = asyncio.Event()

    # -- lifecycle --------------------------------------------------------------------------------
    async def open(self) -> MavLink:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.kind == "udpin":
            transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), sock=_bind_udp(ep))
            self._transport = transport
        elif ep.kind == "udpout":
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self),
                remote_addr=None,
                local_addr=(_any_local(ep.host), 0),
                family=_family(ep.host),
            )
            self._transport = transport
            self._peer = (ep.host, ep.port)
            self.connected.set()
        elif ep.kind == "tcp":
            self._tasks.append(asyncio.create_task(self._tcp_client(), name="link-tcp"))
        elif ep.kind == "tcpin":
            try:
                self._server = await loop.create_server(lambda: _StreamProtocol(self), ep.host, ep.port)
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                raise LinkError(_in_use(ep, "TCP")) from None
        elif ep.kind == "serial":
            self._open_serial(ep)
        else:  # pragma: no cover - parse_endpoint refuses it
            raise LinkError(f"unknown link kind {ep.kind}")
        if self.heartbeat_hz > 0:
            self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="link-heartbeat"))
        return self

    async def close(self) -> None:
        self._closed = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._serial_fd is not None:
            asyncio.get_running_loop().remove_reader(self._serial_fd)
            os.close(self._serial_fd)
            self._serial_fd = None

    async def __aenter__(self) -> MavLink:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a UDP/TCP-server link (for ``udpin:127.0.0.1:0``)."""
        if self._transport is not None:
            return self._transport.get_extra_info("sockname")[:2]
        if self._server is not None and self._server.sockets:
            return self._server.sockets[0].getsockname()[:2]
        return None

    # -- receiving --------------------------------------------------------------------------------
    def add_listener(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def remove_listener(self, fn: Listener) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    async def recv_match(
        self,
        type: str | set[str] | None = None,
        *,
        timeout: float = 1.0,
        condition: Callable[[Message], bool] | None = None,
    ) -> Message | None:
        """The next message of ``type`` (and matching ``condition``) within ``timeout`` s, else None."""
        types = {type} if isinstance(type, str) else type
        fut: asyncio.Future[Message] = asyncio.get_running_loop().create_future()

        def listener(msg: Message) -> None:
            if fut.done() or (types is not None and msg.get_type() not in types):
                return
            if condition is None or condition(msg):
                fut.set_result(msg)

        self.add_listener(listener)
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            return None
        finally:
            self.remove_listener(listener)

    def _feed(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        """Bytes from the transport: parse, count, record, dispatch. Never raises."""
        self.stats.rx_bytes += len(data)
        good = self._parse(data, udp=addr is not None)
        if addr is not None and self.endpoint.kind == "udpin" and self._peer != addr:
            self._consider_peer(addr, good)
        if self._held or self._buffered:
            self._buffered.extend(good)
        else:
            self._dispatch(good)

    def _consider_peer(self, addr: tuple[str, int], good: list[Message]) -> None:
        """udpin: move the peer to ``addr`` if the datagram held a CRC-valid packet of a known message (pymavlink
        hands on an unknown message id as ``UNKNOWN_<id>`` without checking its CRC) from the vehicle's system."""
        if any(not m.get_type().startswith("UNKNOWN_") for m in good):  # (good: the vehicle's system only)
            self._peer = addr
            self.stats.peer_changes += 1
            self.connected.set()
        else:
            self.stats.peer_refused += 1

    def _drop(self, reason: str, nbytes: int) -> None:
        st = self.stats
        st.bad_packets += 1
        st.bad_bytes += nbytes
        st.dropped[reason] = st.dropped.get(reason, 0) + 1

    def _parse(self, data: bytes, udp: bool) -> list[Message]:
        """The good messages in ``data`` through pymavlink's robust parser; counts them and the bad bytes."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # robust parsing should not raise; never let a packet kill the link
            log.debug("parser raised %r; resetting the parser", exc)
            msgs = []
            self._parser = self._new_parser()
            self._drop("parser_error", len(data))
        if udp and self._parser.buf_len() > 0:
            # MAVLink over UDP never splits a packet across datagrams: a leftover is a truncated packet.
            self._drop("truncated", self._parser.buf_len())
            self._parser = self._new_parser()
        good = []
        for msg in msgs:
            name = msg.get_type()
            if name == "BAD_DATA":  # bad magic, length, CRC or signature
                self._drop(bad_data_reason(msg.reason, msg.data), len(msg.data))
                continue
            if sender(msg)[0] != self.vehicle_sysid:  # another vehicle, a GCS, a stranger: not ours to read
                self.stats.dropped["other_system"] = self.stats.dropped.get("other_system", 0) + 1
                continue
            if name.startswith("UNKNOWN_") and self.signing and not self._unknown_signed(msg):
                continue
            self._count_rx(msg, name)
            if is_signed_packet(msg.get_msgbuf()):  # (get_signed() is False without a key to check it)
                self.stats.signed_rx += 1
            good.append(msg)
        return good

    def _unknown_signed(self, msg: Message) -> bool:
        """A link with a key: is an ``UNKNOWN_<id>`` (e.g. PX4's EVENT), which pymavlink hands on without checking
        its signature, signed with the key? Checked by pymavlink's ``check_signature`` (replay window included);
        dropped and counted if not."""
        buf = msg.get_msgbuf()
        if not is_signed_packet(buf):
            self._drop("unsigned", len(buf))
            return False
        if not self._parser.check_signature(bytearray(buf), *sender(msg)):
            self._drop("bad_sign", len(buf))
            return False
        return True

    def _new_parser(self) -> mavlink.MAVLink:
        """A robust pymavlink parser that checks signatures with the link's ``mav.signing`` (the same object:
        a key set up there signs what is sent and checks what arrives). A parser of its own, so the partial
        packet it holds can be dropped (a truncated datagram) without touching the encoder's state."""
        parser = _Parser(None)
        parser.robust_parsing = True
        parser.signing = self.mav.signing
        return parser

    def _dispatch(self, msgs: Iterable[Message]) -> None:
        """Record and hand on each of ``msgs`` (an iterable of good messages); the rest are buffered if a
        listener holds the link."""
        now = time.time()
        recorder = self.recorder
        listeners = tuple(self._listeners)  # as when the datagram arrived
        it = iter(msgs)
        self._dispatching = True
        try:
            for msg in it:
                if recorder is not None:
                    try:
                        recorder("in", bytes(msg.get_msgbuf()), now)
                    except Exception:  # a full disk must not stop the flight
                        log.exception("recorder failed")
                for fn in listeners:
                    try:
                        fn(msg)
                    except Exception:
                        log.exception("link listener %r failed on %s", fn, msg.get_type())
                if self._held:
                    self._buffered.extendleft(reversed(list(it)))
                    return
        finally:
            self._dispatching = False

    def hold(self) -> None:
        """Stop dispatching after the message being dispatched (see the class docstring)."""
        self._held = True

    def resume(self) -> None:
        """Dispatch what was buffered while held, in order, until a listener holds again."""
        self._held = False
        if self._dispatching:  # called from a listener: the dispatch under way goes on by itself
            return
        if self._buffered:  # one dispatch for all of them: it buffers the rest again if a listener holds
            msgs = list(self._buffered)
            self._buffered.clear()
            self._dispatch(msgs)

    def _count_rx(self, msg: Message, name: str) -> None:
        st = self.stats
        st.rx_packets += 1
        st.by_type[name] = st.by_type.get(name, 0) + 1
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) % 256
            if gap < 128:  # larger "gaps" are reorders/duplicates or a restarted sender
                st.rx_seq_lost += gap
        self._last_seq[key] = seq

    # -- signing ----------------------------------------------------------------------------------
    def sign_with(self, key: bytes, link_id: int = 0) -> None:
        """MAVLink 2 signing with ``key`` from now on (before :meth:`open`): every packet sent is signed, and only
        packets signed with ``key`` are handed on (``offboard.core.keys.setup_signing``; the signing timestamp
        starts at the wall clock, as the spec wants)."""
        setup_signing(self.mav.signing, key, link_id, time.time())

    @property
    def signing(self) -> bool:
        """Does the link sign and check (a key was given)?"""
        return self.mav.signing.secret_key is not None

    # -- sending ----------------------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        """Encode ``msg`` (a pymavlink message object) with our sysid/compid and sequence (signed if
        ``mav.signing`` says so), and send it: ``self.mav.send``."""
        self.mav.send(msg)

    def _write_packet(self, buf: bytes) -> None:
        now = time.time()
        sent = False
        try:
            if self._serial_fd is not None:
                os.write(self._serial_fd, buf)
                sent = True
            elif self._transport is None or self._transport.is_closing():
                pass
            elif self.endpoint.kind in ("udpin", "udpout"):
                if self._peer is not None:
                    self._transport.sendto(buf, self._peer)  # type: ignore[attr-defined]
                    sent = True
            else:
                self._transport.write(buf)  # type: ignore[attr-defined]
                sent = True
        except OSError as exc:
            log.debug("send failed: %r", exc)
            self.stats.tx_errors += 1
            return
        if not sent:  # no peer yet (udpin before the first packet) or not connected
            self.stats.tx_errors += 1
            return
        self.stats.tx_packets += 1
        self.stats.tx_bytes += len(buf)
        if self.recorder is not None:
            try:
                self.recorder("out", buf, now)
            except Exception:
                log.exception("recorder failed")

    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            self.send_heartbeat()
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    # -- transports -------------------------------------------------------------------------------
    async def _tcp_client(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        while not self._closed:
            try:
                _transport, protocol = await loop.create_connection(lambda: _StreamProtocol(self), ep.host, ep.port)
            except OSError as exc:
                log.debug("tcp connect to %s failed: %r; retrying", ep, exc)
                await asyncio.sleep(0.5)
                continue
            await protocol.lost
            self._transport = None
            self.connected.clear()
            if not self._closed:
                await asyncio.sleep(0.2)

    def _open_serial(self, ep: Endpoint) -> None:
        import termios
        import tty

        fd = os.open(ep.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if os.isatty(fd):
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                speed = _baud_constants()[ep.baud]
                attrs[4] = attrs[5] = speed  # ispeed, ospeed
                attrs[2] |= termios.CLOCAL | termios.CREAD
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except Exception:
            os.close(fd)
            raise
        self._serial_fd = fd
        asyncio.get_running_loop().add_reader(fd, self._serial_readable)
        self.connected.set()

    def _serial_readable(self) -> None:
        assert self._serial_fd is not None
        try:
            data = os.read(self._serial_fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            log.warning("serial read failed: %r", exc)
            return
        if data:
            self._feed(data)


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: MavLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link._feed(data, addr[:2])

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable: the peer is not up yet
        log.debug("udp error: %r", exc)


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, link: MavLink) -> None:
        self.link = link
        self.lost: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.link._transport is not None and self.link.endpoint.kind == "tcpin":
            self.link._transport.close()  # one client at a time: the newest wins
        self.link._transport = transport
        self.link.connected.set()

    def data_received(self, data: bytes) -> None:
        self.link._feed(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(None)


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def _bind_udp(ep: Endpoint) -> socket.socket:
    """The udpin socket, bound without SO_REUSEADDR / SO_REUSEPORT: a port in use is a :class:`LinkError`."""
    sock = socket.socket(_family(ep.host), socket.SOCK_DGRAM)
    try:
        sock.bind((ep.host, ep.port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(_in_use(ep, "UDP")) from None
        raise
    sock.setblocking(False)
    return sock


def _in_use(ep: Endpoint, proto: str) -> str:
    return (f"{ep}: {proto} port {ep.port} on {ep.host} is already in use (another flight or MAVLink client on "
            "this machine?); choose a free port")


def sender(msg: Message) -> tuple[int, int]:
    """(system, component) of a message's sender; of an ``UNKNOWN_<id>`` from its header bytes (pymavlink sets no
    header on those)."""
    if msg.get_type().startswith("UNKNOWN_"):
        buf = msg.get_msgbuf()
        v2 = buf[0] == mavlink.PROTOCOL_MARKER_V2
        return int(buf[5] if v2 else buf[3]), int(buf[6] if v2 else buf[4])
    return msg.get_srcSystem(), msg.get_srcComponent()



def _any_local(host: str) -> str:
    return "::1" if ":" in host else "127.0.0.1" if is_loopback(host) else "0.0.0.0"


def message_name(msg_id: int) -> str:
    """``'HIGHRES_IMU'`` for 105 (for logs and for SET_MESSAGE_INTERVAL configs)."""
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"MSG_{msg_id}"


def message_id(name: str) -> int:
    """The numeric id of a message name, e.g. ``message_id('ATTITUDE_QUATERNION') == 31``."""
    value = getattr(mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
    if value is None:
        raise LinkError(f"unknown MAVLink message {name!r}")
    return int(value)


def result_name(result: int) -> str:
    """``'MAV_RESULT_DENIED'`` for 2: how refusals are reported."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"
