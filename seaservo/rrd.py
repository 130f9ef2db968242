"""Reading a seaservo recording (.rrd) back: row counts, columns, the mission, the figures.

Owns the way back from Rerun to numbers, with Rerun's own reader
(``rerun.chunk.RrdReader``; ``rr.dataframe`` is gone in 0.41): the number of rows per
entity (what the tests check against the messages of a run), the columns of one entity
sorted by step, the run's Config (logged as the static ``config`` document), and a
:class:`seaservo.loop.mission.MissionResult` rebuilt from the recorded truth, commands, plans and
estimates, so that the figures of ``seaservo.report`` are drawn from the recording
(``seaservo plots DIR``). Entity paths: ``services/recorder/telemetry.py``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from common.config import Config
from common.messages import Plan
from seaservo.loop.mission import MissionResult
from services.recorder.telemetry import (
    ENTITY,
    INPUT_NAMES,
    STATE_NAMES,
    input_entity,
    state_entity,
)

__all__ = [
    "RECORDING",
    "entity_rows",
    "find_recordings",
    "mission_from_recording",
    "read_columns",
    "read_config",
    "write_plots",
]

#: the file name of a run's recording in its output directory
RECORDING = "recording.rrd"


def _store(path: Path | str) -> Any:
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).store()


#: The column of a chunk's row ids: a row split over several chunks (Rerun splits a
#: chunk by its components when it grows large) has the same id in each.
ROW_ID = "rerun.controls.RowId"


def entity_rows(path: Path | str) -> dict[str, int]:
    """Return {entity path (no leading "/"): number of temporal rows} of a recording (a row
    split over several chunks counts once)."""
    ids: dict[str, set[Any]] = defaultdict(set)
    for chunk in _store(path).stream():
        if not chunk.is_static:
            batch = chunk.to_record_batch()
            ids[str(chunk.entity_path).lstrip("/")].update(batch.column(ROW_ID).to_pylist())
    return {k: len(v) for k, v in ids.items()}


def read_columns(path: Path | str, entity: str, names: Sequence[str]) -> dict[str, list[Any]]:
    """Return the temporal rows of ``entity``: {"step": [...], name: [...]} sorted by step.

    ``names`` are the column names (e.g. ``"Scalars:scalars"`` or an AnyValues field),
    joined by row id over the chunks the row was split into; rows without one of them are
    skipped. Ties in step are ordered by the ``wall`` time line (the message's stamp), then
    as stored (rows sent as columns have no log time).
    """
    found: dict[Any, dict[str, Any]] = {}
    order: dict[Any, tuple[int, float, int]] = {}
    want = "/" + entity.lstrip("/")
    for chunk in _store(path).stream():
        if chunk.is_static or str(chunk.entity_path) != want:
            continue
        batch = chunk.to_record_batch()
        present = [n for n in names if n in batch.schema.names]
        if not present:
            continue
        row_ids = batch.column(ROW_ID).to_pylist()
        steps = batch.column("step").to_pylist()
        wall = (
            batch.column("wall").cast("int64").to_pylist()
            if "wall" in batch.schema.names
            else [0] * len(steps)
        )
        cols = {n: batch.column(n).to_pylist() for n in present}
        for i, (rid, st, t) in enumerate(zip(row_ids, steps, wall, strict=True)):
            row = found.setdefault(rid, {})
            order.setdefault(rid, (st, t, len(order)))
            for n in present:
                row[n] = cols[n][i]
    rows = sorted((order[rid], row) for rid, row in found.items() if len(row) == len(names))
    out: dict[str, list[Any]] = {"step": [key[0] for key, _ in rows]}
    for n in names:
        out[n] = [row[n] for _, row in rows]
    return out


def _scalars(path: Path | str, entity: str) -> tuple[list[int], list[float]]:
    cols = read_columns(path, entity, ["Scalars:scalars"])
    return cols["step"], [float(v[0]) for v in cols["Scalars:scalars"]]


def read_config(path: Path | str) -> Config:
    """Return the Config the run was made with (its static ``config`` document)."""
    for chunk in _store(path).stream():
        if str(chunk.entity_path) == "/" + ENTITY["config"]:
            text = chunk.to_record_batch().column("TextDocument:text").to_pylist()[-1][0]
            return msgspec.json.decode(text, type=Config)
    raise ValueError(f"{path}: no config document in the recording")


def mission_from_recording(path: Path | str, steps: int | None = None) -> MissionResult:
    """Return the mission of a recording on its step grid k = 0..steps.

    ``steps`` defaults to the last commanded step + 1 (a distributed run goes on sending
    a few commands after the mission's end, until the actuator is stopped).
    The true state before each step (from the Truth rows, held where a step has none),
    the command sent at each step (0 where none), the triggers at the plans' ``k_start``,
    the Plan messages (as the planner published them, stamped with the mission time of
    their first step) and the ok estimates.
    """
    cfg = read_config(path)
    cmd_steps, _ = _scalars(path, input_entity("u"))
    if steps is None:
        steps = max(cmd_steps) + 1 if cmd_steps else 0
    states = np.tile(np.asarray(cfg.scenario.x_in, dtype=float), (steps + 1, 1))
    have = np.zeros(steps + 1, dtype=bool)
    for i, name in enumerate(STATE_NAMES):
        for k, v in zip(*_scalars(path, state_entity(name, "true")), strict=True):
            if 0 <= k <= steps:
                states[k, i] = v
                have[k] = True
    for k in range(1, steps + 1):
        if not have[k]:
            states[k] = states[k - 1]
    controls = np.zeros((steps, 3))
    for i, name in enumerate(INPUT_NAMES):
        for k, v in zip(*_scalars(path, input_entity(name)), strict=True):
            if 0 <= k < steps:
                controls[k, i] = v
    fields = ["plan_id", "k", "k_start", "d_i", "status", "J", "solve_ms", "controls", "states"]
    cols = read_columns(path, ENTITY["plan"], fields)
    triggered = np.zeros(steps, dtype=int)
    plans: list[Plan] = []
    dt = cfg.scenario.dt
    for j in range(len(cols["step"])):
        k0 = int(cols["k_start"][j][0])
        if not 0 <= k0 < steps:
            continue
        triggered[k0] = 1
        plan_controls = np.asarray(cols["controls"][j], dtype=float).reshape(-1, 3)
        plans.append(
            Plan(
                stamp=k0 * dt,  # the mission time of its first step (wall time: the timeline)
                k=int(cols["k"][j][0]),
                plan_id=int(cols["plan_id"][j][0]),
                k_start=k0,
                dt=dt,
                controls=plan_controls.tolist(),
                states=np.asarray(cols["states"][j], dtype=float).reshape(-1, 4).tolist(),
                d_i=int(cols["d_i"][j][0]),
                solve_ms=float(cols["solve_ms"][j][0]),
                status=str(cols["status"][j][0]),  # type: ignore[arg-type]
                J=float(cols["J"][j][0]),
            )
        )
    t = np.arange(steps + 1, dtype=np.float64) * cfg.scenario.dt
    result = MissionResult(cfg, cfg.trigger.policy, t, states, controls, triggered, plans=plans)
    est: dict[int, list[float]] = defaultdict(list)
    for name in STATE_NAMES:
        for k, v in zip(*_scalars(path, state_entity(name, "estimate")), strict=True):
            est[k].append(v)
    result.measured = [
        (k, np.asarray(v)) for k, v in sorted(est.items()) if len(v) == 4 and 0 <= k <= steps
    ]
    result.frames = entity_rows(path).get(ENTITY["image"], 0)
    return result


def find_recordings(directory: Path) -> list[Path]:
    """Return ``DIR/recording.rrd`` or, failing that, every ``DIR/*/recording.rrd``."""
    own = directory / RECORDING
    if own.exists():
        return [own]
    return sorted(directory.glob(f"*/{RECORDING}"))


def write_plots(recordings: Iterable[Path], out: Path) -> list[Path]:
    """Write states.png, triggers.png and inputs.png (paper Fig. 5-7) of the recordings,
    all runs in each figure, drawn from the recorded data; return the files written."""
    from seaservo.report import plot_inputs, plot_states, plot_triggers

    results = [mission_from_recording(p) for p in recordings]
    if not results:
        raise ValueError("no recording to plot")
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "states.png", out / "triggers.png", out / "inputs.png"]
    plot_states(results, files[0])
    plot_triggers(results, files[1])
    plot_inputs(results, files[2])
    return files
