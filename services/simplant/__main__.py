"""``python -m services.simplant --config F``: the simulated world."""

from services.simplant.service import main

raise SystemExit(main())
