"""``python -m service``: the same as ``ffsm serve`` (what the Docker image runs)."""

from service.cli import main

raise SystemExit(main())
