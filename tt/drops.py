"""What the tools (`tt up`, `tt bench`) do with a message they cannot use: drop it, count it, log it.

Anyone on the bus can put anything on a key a tool listens to; a malformed `tt/sim/outcome` must not print
a traceback from the subscriber's thread or stop the tool. `DroppingHandler` wraps a subscriber callback:
the message is decoded there, and a payload that does not decode (or a handler that cannot use it) is
dropped, counted per key, and logged at most once per `LOG_EVERY_S` of wall time, with the count since.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from interfaces import keys
from interfaces.codec import DecodeError

#: At most one log line per this many seconds of wall time, however many messages are dropped [s].
LOG_EVERY_S = 5.0


class Drops:
    """Counts of dropped messages per key, shared by a tool's subscribers; logging rate-limited."""

    def __init__(self, log: logging.Logger, log_every_s: float = LOG_EVERY_S) -> None:
        self.log = log
        self.log_every_s = log_every_s
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._logged_at: float | None = None
        self._unlogged = 0

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def drop(self, key: str, reason: str) -> None:
        with self._lock:
            self.counts[key] += 1
            self._unlogged += 1
            now = time.monotonic()
            if self._logged_at is not None and now - self._logged_at < self.log_every_s:
                return
            self._logged_at, count, self._unlogged = now, self._unlogged, 0
        self.log.warning(f"dropped {count} message(s) it could not use (last: {key}: {reason[:200]}); "
                         f"{self.total} dropped so far")

    def handler(self, fn: Callable[[Any], None],
                decoder: Callable[[bytes], Any] | None = None) -> Callable[[Any], None]:
        """A subscriber callback that decodes the sample by its key (or with `decoder`, e.g. a FlatCodec's
        `unpack`, which raises DecodeError the same way) and passes the message to `fn`."""
        def on(sample: Any) -> None:
            self.use(str(sample.key_expr), sample.payload.to_bytes(), fn, decoder)
        return on

    def use(self, key: str, payload: bytes, fn: Callable[[Any], None],
            decoder: Callable[[bytes], Any] | None = None) -> None:
        """Decode `payload` of `key` (or with `decoder`) and pass the message to `fn`; what does not decode, or
        what `fn` cannot use, is dropped and counted. For a callback (`handler`) and for payloads taken from a
        Zenoh ring alike."""
        try:
            msg = keys.decode(key, payload) if decoder is None else decoder(payload)
        except (DecodeError, ValueError, KeyError, RecursionError) as exc:
            self.drop(key, f"{type(exc).__name__}: {exc}")
            return
        try:
            fn(msg)
        except (ValueError, TypeError, KeyError, AttributeError) as exc:  # decoded, but not what it said
            self.drop(key, f"{type(exc).__name__}: {exc}")
