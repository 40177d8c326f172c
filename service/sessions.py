"""Bounded store of stateful control sessions with idle expiry, bounded in total and per owner."""

from __future__ import annotations

import math
import secrets
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from runtime import ControlSession


class SessionLimitReached(RuntimeError):
    """The store holds ``max_sessions`` live sessions, or the owner its ``max_per_owner``; a slot
    frees by expiry in ``retry_after_s`` seconds at the latest (sooner if one is deleted)."""

    def __init__(self, message: str, retry_after_s: int = 1) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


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
    owner: str = ""
    """Who created it (the service: a digest of the bearer token, or the client's address without one)."""

    def step_velocities(self, measured: BaseVelocities) -> BaseVelocities:
        """The base velocities of the next step: the measured ones; at the first step, the initial
        state's where none were measured."""
        return measured.or_else(self.initial_velocities) if self.session.steps == 0 else measured


class Reservation:
    """Room for one session held in a :class:`SessionStore` (:meth:`SessionStore.reserve`)."""

    def __init__(self, store: SessionStore, owner: str) -> None:
        self.store = store
        self.owner = owner
        self.released = False

    def release(self) -> None:
        """Give the room back (once; :meth:`SessionStore.create` does when it fills it)."""
        if not self.released:
            self.released = True
            self.store._unreserve(self.owner)


class SessionStore:
    """At most ``max_sessions`` sessions, and at most ``max_per_owner`` of one owner (``None``: no
    bound of its own); one unused for ``idle_s`` seconds is gone (``get`` → None).

    Ordered by last use, so expiry is a scan from the front that stops at the first live one.
    """

    def __init__(self, max_sessions: int, idle_s: float, clock: Callable[[], float] = time.monotonic,
                 on_expire: Callable[[int], None] | None = None, max_per_owner: int | None = None) -> None:
        self.max_sessions = max_sessions
        self.max_per_owner = max_per_owner
        self.idle_s = idle_s
        self.clock = clock
        self.on_expire = on_expire
        self._items: OrderedDict[str, SessionEntry] = OrderedDict()
        self._owned: dict[str, int] = {}
        self._reserved: dict[str, int] = {}
        """Sessions being made, by owner (:meth:`reserve`)."""

    def owned(self, owner: str) -> int:
        """Live sessions of ``owner``."""
        return self._owned.get(owner, 0)

    def _forget(self, entry: SessionEntry) -> None:
        left = self._owned[entry.owner] - 1
        if left:
            self._owned[entry.owner] = left
        else:
            del self._owned[entry.owner]

    def _retry_after(self, owner: str | None) -> int:
        """Whole seconds until the least recently used session (of ``owner``; ``None``: of all) expires."""
        oldest = next((e for e in self._items.values() if owner is None or e.owner == owner), None)
        wait = self.idle_s if oldest is None else oldest.last_used + self.idle_s - self.clock()
        return max(1, math.ceil(wait))

    def __len__(self) -> int:
        return len(self._items)

    def purge(self) -> int:
        now, n = self.clock(), 0
        while self._items:
            key, entry = next(iter(self._items.items()))
            if now - entry.last_used <= self.idle_s:
                break
            del self._items[key]
            self._forget(entry)
            n += 1
        if n and self.on_expire:
            self.on_expire(n)
        return n

    def check_room(self, owner: str) -> None:
        """:class:`SessionLimitReached` where a session of ``owner`` would not fit now (the store or the
        owner is full, the sessions being made counted as held)."""
        self.purge()
        making = self._reserved.get(owner, 0)
        if self.max_per_owner is not None and self.owned(owner) + making >= self.max_per_owner:
            more = f" ({making} of them being planned)" if making else ""
            raise SessionLimitReached(f"this client holds its maximum of {self.max_per_owner} sessions{more}; "
                                      "delete one or wait for its idle ones to expire", self._retry_after(owner))
        if len(self._items) + sum(self._reserved.values()) >= self.max_sessions:
            raise SessionLimitReached(f"the server holds its maximum of {self.max_sessions} sessions; "
                                      "delete one or wait for idle ones to expire", self._retry_after(None))

    def reserve(self, owner: str) -> Reservation:
        """Room for one session of ``owner`` while it is being made (a ``dls-plan`` session's planning),
        counted against both bounds as a held session is, so that creations planned side by side cannot
        overrun them; :class:`SessionLimitReached` where there is none. :meth:`create` with the reservation
        fills it; :meth:`Reservation.release` gives it back."""
        self.check_room(owner)
        self._reserved[owner] = self._reserved.get(owner, 0) + 1
        return Reservation(self, owner)

    def _unreserve(self, owner: str) -> None:
        left = self._reserved[owner] - 1
        if left:
            self._reserved[owner] = left
        else:
            del self._reserved[owner]

    def create(self, entry: SessionEntry, reservation: Reservation | None = None) -> str:
        """Hold ``entry`` under a new random id, in the room of ``reservation`` (of this store and the
        entry's owner, which it uses up) or else :class:`SessionLimitReached` when the store or the entry's
        owner is full."""
        if reservation is None:
            self.check_room(entry.owner)
        elif reservation.store is not self or reservation.owner != entry.owner or reservation.released:
            raise ValueError("create: the reservation is not this store's for this owner, or was used")
        sid = secrets.token_urlsafe(16)
        entry.last_used = self.clock()
        self._items[sid] = entry
        self._owned[entry.owner] = self.owned(entry.owner) + 1
        if reservation is not None:
            reservation.release()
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
        entry = self._items.pop(sid, None)
        if entry is None:
            return False
        self._forget(entry)
        return True
