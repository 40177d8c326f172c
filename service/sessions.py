"""Bounded store of stateful control sessions with idle expiry."""

from __future__ import annotations

import secrets
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from runtime import ControlSession


class SessionLimitReached(RuntimeError):
    """The store holds ``max_sessions`` live sessions."""


@dataclass(frozen=True)
class BaseVelocities:
    """Measured base velocities in I, as a request gives them (``None``: derived from the model)."""

    linear: list[float] | None = None
    """m/s, ``(3,)``."""
    angular: list[float] | None = None
    """rad/s, ``(3,)``."""

    def or_else(self, other: BaseVelocities) -> BaseVelocities:
        """These velocities, each missing one taken from ``other``."""
        return BaseVelocities(self.linear if self.linear is not None else other.linear,
                              self.angular if self.angular is not None else other.angular)


@dataclass
class SessionEntry:
    """One stateful session of the HTTP API."""

    session: ControlSession
    initial_velocities: BaseVelocities
    """The velocities given with the initial state: they serve the first step (the initial instant)."""
    last_used: float = 0.0
    """Clock time of the last use (the store sets it)."""

    def step_velocities(self, measured: BaseVelocities) -> BaseVelocities:
        """The base velocities of the next step: the measured ones; at the first step, the initial
        state's where none were measured."""
        return measured.or_else(self.initial_velocities) if self.session.steps == 0 else measured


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
        self._items: OrderedDict[str, SessionEntry] = OrderedDict()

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

    def create(self, entry: SessionEntry) -> str:
        """Hold ``entry`` under a new random id; :class:`SessionLimitReached` when full."""
        self.purge()
        if len(self._items) >= self.max_sessions:
            raise SessionLimitReached(f"the server holds its maximum of {self.max_sessions} sessions; "
                                      "delete one or wait for idle ones to expire")
        sid = secrets.token_urlsafe(16)
        entry.last_used = self.clock()
        self._items[sid] = entry
        return sid

    def get(self, sid: str) -> SessionEntry | None:
        self.purge()
        entry = self._items.get(sid)
        if entry is not None:
            entry.last_used = self.clock()
            self._items.move_to_end(sid)
        return entry

    def delete(self, sid: str) -> bool:
        self.purge()
        return self._items.pop(sid, None) is not None
