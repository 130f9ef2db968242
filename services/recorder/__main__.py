"""``python -m services.recorder --config F --rrd PATH``: run the recorder (service.py)."""

from __future__ import annotations

from services.recorder.service import main

raise SystemExit(main())
