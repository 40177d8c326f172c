"""Bounded store of stateful control sessions with idle expiry."""

from __future__ import annotations

import secrets
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


class SessionLimitReached(RuntimeError):
    """The store holds ``max_sessions`` live sessions."""


@dataclass
class Entry:
    session: Any
    last_used: float
    extra: dict[str, Any] = field(default_factory=dict)


class SessionStore:
    """At most ``max_sessions`` sessions; one unused for ``idle_s`` seconds is gone (``get`` → None).

    Ordered by last use, so expiry is a scan from the front that stops at the first live one.
    """

    def __init__(self, max_sessions: int, idle_s: float, clock: Callable[[], float] = time.monotonic,
                 on_expire: Callable[[int], None] | None = None) -> None:
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.clock = clock
        self.on_expire = on_expire
        self._items: OrderedDict[str, Entry] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def purge(self) -> int:
        now, n = self.clock(), 0
        while self._items:
            key, entry = next(iter(self._items.items()))
            if now - entry.last_used <= self.idle_s:
                break
            del self._items[key]
            n += 1
        if n and self.on_expire:
            self.on_expire(n)
        return n

    def create(self, session: Any, **extra: Any) -> str:
        self.purge()
        if len(self._items) >= self.max_sessions:
            raise SessionLimitReached(f"the server holds its maximum of {self.max_sessions} sessions; "
                                      "delete one or wait for idle ones to expire")
        sid = secrets.token_urlsafe(16)
        self._items[sid] = Entry(session, self.clock(), dict(extra))
        return sid

    def get(self, sid: str) -> Entry | None:
        self.purge()
        entry = self._items.get(sid)
        if entry is not None:
            entry.last_used = self.clock()
            self._items.move_to_end(sid)
        return entry

    def delete(self, sid: str) -> bool:
        self.purge()
        return self._items.pop(sid, None) is not None
