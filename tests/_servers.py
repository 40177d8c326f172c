"""The one helper to start-and-wait for HTTP servers in tests and benches (stdlib only).

``free_port()`` gives a free loopback TCP port; ``wait_ready(url, timeout)`` polls ``url`` until
the server answers with any HTTP status, which it returns (the caller asserts on it).
"""

from __future__ import annotations

import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request

_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never through a proxy


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, timeout: float = 60.0, process: subprocess.Popen | threading.Thread | None = None,
               interval: float = 0.1) -> int:
    """Poll ``GET url`` until an HTTP response comes back and return its status code.

    ``process``, the server's process or thread, is watched: if it ends first, or after
    ``timeout`` seconds, ``RuntimeError`` says so (with a process's output when it had a pipe).
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            with _DIRECT.open(url, timeout=2) as response:
                return int(response.status)
        except urllib.error.HTTPError as exc:  # an HTTP answer, e.g. 503 while not ready
            return int(exc.code)
        except (urllib.error.URLError, OSError):
            pass
        if process is not None and not _alive(process):
            raise RuntimeError(f"the server exited before answering {url}{_output(process)}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server did not answer {url} within {timeout} s")
        time.sleep(interval)


def _alive(process: subprocess.Popen | threading.Thread) -> bool:
    return process.is_alive() if isinstance(process, threading.Thread) else process.poll() is None


def _output(process: subprocess.Popen | threading.Thread) -> str:
    if isinstance(process, subprocess.Popen) and process.stdout is not None:
        out = process.stdout.read()
        text = out.decode(errors="replace") if isinstance(out, bytes) else str(out)
        return f" (exit code {process.returncode}):\n{text[-4000:]}"
    return ""
