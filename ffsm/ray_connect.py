"""The one way ``ffsm validate --ray`` and ``ffsm sweep`` reach Ray (imported only by those commands)."""

from __future__ import annotations

import socket


def connect_ray(address: str | None, num_cpus: int | None = None) -> bool:
    """Join the Ray cluster at ``address`` (``host:port`` of its head, ``ray://host:port``, or ``auto``), or
    start a local Ray of ``num_cpus`` CPUs (default all) when ``address`` is ``None``; a Ray already running
    in this process is used as it is. Returns True when this call started or joined it (the caller then
    shuts it down). A ``host:port`` where nothing answers is a ``ValueError`` naming it, after at most 5 s
    (Ray itself would wait minutes)."""
    import ray

    if ray.is_initialized():
        return False
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        return True
    expected = f"--ray: expected a running Ray cluster at {address!r} (ray start --head)"
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if sep and port.isdigit():
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=5.0).close()
        except OSError as exc:
            raise ValueError(f"{expected}, nothing answers there ({exc.strerror or exc})") from None
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{expected}, could not connect ({type(exc).__name__}: "
                         f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''})") from None
    return True
