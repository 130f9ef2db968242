"""``python -m services.vision --config F``: the vision service."""

from services.vision.service import main

raise SystemExit(main())
