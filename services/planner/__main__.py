"""``python -m services.planner --config F``: run the planner service (service.py)."""

from __future__ import annotations

from services.planner.service import main

raise SystemExit(main())
