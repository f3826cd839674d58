"""MAVLink 2 signing: enable_signing, refusing unsigned and badly signed frames, the epoch."""

from __future__ import annotations

from collections.abc import Iterable

from mavform.link import undo_stream_timestamp
from sitl.api import Severity
from sitl.autopilot.receiver import _Link

#: Messages a vehicle with signing on accepts unsigned (PX4 ``accept_unsigned``: RADIO_STATUS).
SIGNING_UNSIGNED_OK = frozenset({109})
_SIGNING_EPOCH = 1420070400  # MAVLink signing timestamps count 10 us units from 2015-01-01


class Signing:
    """Signing on every link (a part of :class:`sitl.autopilot.Autopilot`)."""

    def enable_signing(
        self,
        key: bytes,
        *,
        allow_unsigned: Iterable[int] = SIGNING_UNSIGNED_OK,
        timestamp: int | None = None,
    ) -> None:
        """Require MAVLink 2 signing with the 32-byte ``key`` on every link.

        Outgoing frames are signed (link ids 0, 1, ... in link order); incoming frames
        need a valid signature, except the message ids in ``allow_unsigned``.
        ``timestamp`` is the initial signing time stamp in 10 us units since
        2015-01-01 (default: now, as ``mavutil.setup_signing``).
        """
        key = bytes(key)
        if len(key) != 32:
            raise ValueError(f"a MAVLink signing key has 32 bytes, got {len(key)}")
        ok = frozenset(int(i) for i in allow_unsigned)
        if timestamp is None:
            import time

            timestamp = int(max(time.time() - _SIGNING_EPOCH, 0.0) * 100_000)

        def accept_unsigned(mav, msg_id, ok=ok):
            return msg_id in ok

        for link_id, L in enumerate(self._linklist):
            sg = L.mav.signing
            sg.secret_key = key
            sg.sign_outgoing = True
            sg.allow_unsigned_callback = accept_unsigned
            sg.link_id = link_id
            sg.timestamp = int(timestamp)
        self.signing = True

    def _signing_refusal(self, t: float, L: _Link, m, saved: dict | None) -> None:
        """A frame pymavlink refused for its signature: undo the stream time stamp it
        may have planted (pymavlink records it before checking the hash, so a forged
        frame with a future time stamp would lock out the real sender), say why."""
        self.signing_refused += 1
        buf = m.data
        signed = len(buf) > 13 and buf[0] == 0xFD and bool(buf[2] & 1)
        # The header's layout (MAVLink 2: magic len incompat compat seq sys comp id[3];
        # MAVLink 1: magic len seq sys comp id): a v1 frame is refused as unsigned.
        if len(buf) >= 10 and buf[0] == 0xFD:
            msg_id, src = buf[7] | (buf[8] << 8) | (buf[9] << 16), buf[5]
        elif len(buf) >= 6 and buf[0] == 0xFE:
            msg_id, src = buf[5], buf[3]
        else:
            msg_id, src = -1, 0
        if signed and saved is not None:
            undo_stream_timestamp(L.mav.signing, buf, saved)
        # Short texts (<= 50 characters: one STATUSTEXT, as QGC shows it).
        if signed:
            self._refuse(t, "signing_bad", f"Signing: bad signature, msg {msg_id} from "
                         f"{src} refused", Severity.WARNING)
        else:
            self._refuse(t, "signing_unsigned", f"Signing: unsigned msg {msg_id} from {src} "
                         "refused", Severity.WARNING)
