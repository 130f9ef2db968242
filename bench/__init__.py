"""The benchmark suite of seaservo (``python -m bench``, ``make bench``).

Every module ``bench/bench_<name>.py`` exposes ``run() -> dict``: it measures one stage
and returns JSON-serialisable figures (times in ms unless the key says otherwise). It may
also expose ``report(result: dict) -> str``, a short human-readable table of those
figures. ``python -m bench`` runs them all (or those named on the command line), prints
each report and merges the results into ``bench/results.json``, keyed by module name, so
that one module can be re-run without losing the others' figures.
"""

from __future__ import annotations

__all__: list[str] = []
