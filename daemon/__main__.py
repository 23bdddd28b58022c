"""``python -m daemon`` is ``sonotrackd``."""

from daemon.cli import main

raise SystemExit(main())
