"""MAVLink 2 signing for the app: the key on the app's link, provisioning a vehicle, and the check that refuses to
fly unsigned against a vehicle that signs.

The app builds its :class:`~offboard.app.link.MavLink` itself; :class:`KeyedSource` reaches it through the feature
source's ``attach_link`` hook (called with the link before it opens) and sets the key there, so every packet the
app sends is signed and only packets signed with the key are handed on. The key is held in memory only: it is
never in the settings, the config written to the run folder, the flight record or a log line, and the links here
that carry SETUP_SIGNING have no recorder (the tlog never holds it).
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterable, AsyncIterator, Callable
from typing import Generic, TypeVar

from offboard.app.link import MavLink
from offboard.app.settings import LinkSettings
from offboard.core.keys import KEY_BYTES, signing_timestamp

T = TypeVar("T")


class KeyedSource(Generic[T]):
    """A feature source that, through the app's ``attach_link`` hook, puts ``key`` on the app's link; then hands
    the link on to the wrapped source's own ``attach_link`` (a TIMESYNC source has one) and yields its items."""

    def __init__(self, inner: AsyncIterable[T], key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
        self._inner = inner
        self._key = key

    def attach_link(self, link: MavLink) -> None:
        link.sign_with(self._key)
        attach: Callable[[MavLink], None] | None = getattr(self._inner, "attach_link", None)
        if attach is not None:
            attach(link)

    def __aiter__(self) -> AsyncIterator[T]:
        return self._inner.__aiter__()

    def __repr__(self) -> str:  # never the key
        return f"KeyedSource({self._inner!r})"


def _link(settings: LinkSettings) -> MavLink:
    """A link like the app's, without a recorder (what it carries is never written anywhere)."""
    return MavLink(settings.connect, sysid=settings.sysid, compid=settings.compid, heartbeat_hz=settings.heartbeat_hz,
                   loopback_only=settings.loopback_only, vehicle_sysid=settings.target_system)


async def vehicle_signs(settings: LinkSettings, timeout: float) -> bool | None:
    """Does the vehicle sign its packets? Listens on a key-less link until its first packet (None: nothing from it
    within ``timeout`` s)."""
    link = _link(settings)
    async with link:
        first = await link.recv_match(timeout=timeout)
    if first is None:
        return None
    return link.stats.signed_rx > 0


async def provision(settings: LinkSettings, key: bytes, timeout: float) -> str | None:
    """Send SETUP_SIGNING with ``key`` to the vehicle, then check that it signs with it (a HEARTBEAT that verifies
    with ``key`` within ``timeout`` s). The key travels in clear: only over a link you trust (a USB cable, a
    loopback SITL). None on success, else what failed (one line)."""
    link = _link(settings)
    async with link:
        if await link.recv_match("HEARTBEAT", timeout=timeout) is None:
            return f"no HEARTBEAT from system {settings.target_system} on {settings.connect} within {timeout:g} s"
        # initial_timestamp: the signing clock is the wall clock (the spec's), not the vehicle's
        link.mav.setup_signing_send(settings.target_system, settings.target_component, list(key),
                                    signing_timestamp(time.time()))
        link.sign_with(key)
        if await link.recv_match("HEARTBEAT", timeout=timeout) is None:
            return (f"the vehicle did not sign with the key within {timeout:g} s of SETUP_SIGNING (does it support "
                    "signing? is it signing with another key already?)")
    return None
