"""Telemetry in Rerun: the recording of a run has one row per message, read back with
Rerun's own reader, for the one-process loop and for the distributed system (recorder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import default_config
from seaservo.demo import run_distributed
from seaservo.loop.mission import run_mission
from seaservo.loop.telemetry import SimTelemetry
from seaservo.rrd import entity_rows, mission_from_recording, read_config, write_plots
from services.recorder.telemetry import (
    ENTITY,
    Telemetry,
    input_entity,
    open_stream,
    power_entity,
    state_entity,
)

SIM_DURATION = 6.0
DIST_DURATION = 15.0


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    rrd = tmp_path_factory.mktemp("sim") / "recording.rrd"
    cfg = default_config()
    tel = SimTelemetry(cfg, Telemetry(cfg, open_stream(str(rrd), None)))
    try:
        result = run_mission(
            cfg,
            "selftriggered",
            on_step=tel.on_step,
            duration_s=SIM_DURATION,
        )
    finally:
        tel.close()
    return rrd, result


def test_sim_recording_has_one_row_per_message(sim_run: tuple[Path, object]) -> None:
    rrd, result = sim_run
    rows = entity_rows(rrd)
    steps, plans = result.steps, len(result.plans)  # type: ignore[attr-defined]
    assert plans >= 2
    assert rows[ENTITY["vehicle"]] == steps + 1  # truth at k = 0..steps
    assert rows[state_entity("psi", "true")] == steps + 1
    assert rows[ENTITY["fov"]] == steps + 1  # the 7 margins in one row
    assert rows[ENTITY["plan"]] == plans  # one predicted trajectory per trigger
    assert rows[ENTITY["d_i"]] == plans
    assert rows[ENTITY["solve_ms"]] == plans
    assert rows[input_entity("r")] == steps  # one command per step, with the box (9)
    assert rows[ENTITY["mavlink"]] == steps
    assert rows[ENTITY["estimate"]] == len(result.measured)  # type: ignore[attr-defined]
    assert rows[power_entity("vision")] == 2 * plans  # awake, then asleep, at each trigger


def test_sim_recording_gives_back_the_mission(sim_run: tuple[Path, object], tmp_path: Path) -> None:
    rrd, result = sim_run
    back = mission_from_recording(rrd)
    assert read_config(rrd).scenario.x_in == default_config().scenario.x_in
    np.testing.assert_allclose(back.states, result.states, atol=1e-12)  # type: ignore[attr-defined]
    np.testing.assert_allclose(back.controls, result.controls, atol=1e-12)  # type: ignore[attr-defined]
    assert back.triggered.tolist() == result.triggered.tolist()  # type: ignore[attr-defined]
    assert [p.d_i for p in back.plans] == [p.d_i for p in result.plans]  # type: ignore[attr-defined]
    files = write_plots([rrd, rrd], tmp_path)
    assert all(f.stat().st_size > 0 for f in files)


def test_sim_recording_carries_a_blueprint(sim_run: tuple[Path, object]) -> None:
    from rerun.chunk import RrdReader

    rrd, _ = sim_run
    assert len(RrdReader(str(rrd)).blueprints()) == 1


@pytest.fixture(scope="module")
def distributed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A short periodic mission: vision awake at every step, a frame of each wake."""
    out = tmp_path_factory.mktemp("distributed")
    summary = run_distributed({}, out, "periodic", duration_s=DIST_DURATION, startup_s=8.0)
    return out / "recording.rrd", summary


def test_recorder_drops_nothing_and_logs_one_row_per_message(
    distributed: tuple[Path, dict],
) -> None:
    rrd, summary = distributed
    stats = summary["recorder"]
    received, logged = stats["received"], stats["logged"]
    assert stats["dropped"] == {"messages": 0, "frames": 0}
    assert received == logged
    rows = entity_rows(rrd)
    assert rows[ENTITY["plan"]] == received["Plan"] >= summary["solves"] > 0
    assert rows[ENTITY["d_i"]] == received["Plan"]
    assert rows[ENTITY["mavlink"]] == received["Command"] >= summary["commands_sent"]
    assert rows[input_entity("u")] == received["Command"]
    assert rows[ENTITY["vehicle"]] == received["Truth"] >= summary["truth_steps"]
    assert rows[ENTITY["image"]] == received["Frame"] > 0
    # the frame of each wake (vision/frame, JPEG): one per ok estimate, and the first one
    # of a wake that gave none; frames travel with congestion control DROP: Zenoh may drop
    # one on a busy link
    assert 0.9 * summary["estimates_ok"] <= received["Frame"] <= summary["estimates"]
    # one row per ok estimate: a frame may legitimately give none (e.g. "poor_fit")
    assert rows[ENTITY["estimate"]] == summary["estimates_ok"] >= 0.9 * summary["estimates"]
    power_rows = rows[power_entity("vision")] + rows.get(power_entity("camera"), 0)
    assert power_rows == received["PowerCommand"]
    assert rows[power_entity("vision")] >= 2 * summary["wakes"] - 1  # awake, asleep
    assert summary["cpu_s"]["recorder"] > 0.0
    assert summary["exit_codes"]["recorder"] == 0


def test_distributed_recording_gives_back_the_summary(distributed: tuple[Path, dict]) -> None:
    from seaservo.report import build_summary

    rrd, summary = distributed
    back = build_summary(mission_from_recording(rrd, steps=summary["steps"]))
    assert back["policy"] == "periodic"
    assert back["solves"] == summary["solves"]
    assert back["triggers"] == summary["triggers"]


def test_recorder_shows_the_pilot_the_live_camera_at_a_low_rate(tmp_path: Path) -> None:
    """``recorder.camera_stream``: the topside recorder reads the camera stream itself and
    logs only its keyframes (1 s GOP), at most ``recorder.camera_hz``."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from seaservo.procs import free_udp_port, nested, peer_port_overrides, write_toml
    from tests._camera_support import Sender, streamer

    port = free_udp_port()
    overrides = {
        **peer_port_overrides(),
        "recorder.camera_stream": f"rtp://127.0.0.1:{port}",
        "recorder.camera_hz": 4.0,
    }
    cfg_file = write_toml(tmp_path / "r.toml", nested(overrides))
    rrd = tmp_path / "live.rrd"
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "--config", str(cfg_file), "--rrd", str(rrd)],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    t0 = time.monotonic()
    try:
        time.sleep(9.0)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20.0) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sender.close()
    stats = json.loads(Path(f"{rrd}.stats.json").read_text())
    ran_s = time.monotonic() - t0
    live = stats["received"].get("live_frames", 0)
    # keyframes at 1 per s (the GOP) once the recorder has started (a few seconds on a
    # loaded machine), although 4 per s were allowed: keyframes only, never more than one
    # per second it ran
    assert 3 <= live <= ran_s + 1, (ran_s, stats)
    assert stats["logged"]["Frame"] == live
    assert entity_rows(rrd)[ENTITY["image"]] == live


# -- the recorder's memory: what Rerun's file sink keeps per chunk ---------------------------


def _descriptors(rrd: Path) -> set[tuple[str, str, str]]:
    """Return the component descriptors (archetype, component, type) of a recording: what
    Rerun's file sink keeps a column of, for its footer, with one row per chunk written."""
    from rerun.chunk import RrdReader

    cols = RrdReader(str(rrd)).store().schema().component_columns()
    return {(str(c.archetype), str(c.component), str(c.component_type)) for c in cols}


def test_health_counters_are_two_components_of_the_recording_however_many_there_are(
    tmp_path: Path,
) -> None:
    """Rerun 0.41's FileSink holds, until it writes the footer at close, one row per chunk
    in every index column of the recording (one per component descriptor and timeline), so
    each distinct component costs memory with every chunk written (docs/telemetry.md, "A
    30-minute mission"). The Health counters (dozens per service, named differently by
    each service) were one component each: 138 temporal descriptors, the recorder growing
    ~2.7 MB a minute. They are two (names, values), whatever their number, and read back."""
    from common.messages import Health
    from seaservo.rrd import read_columns

    cfg = default_config()
    found: dict[int, set[tuple[str, str, str]]] = {}
    for n in (1, 80):
        rrd = tmp_path / f"health{n}.rrd"
        tel = Telemetry(cfg, open_stream(str(rrd), None))
        for i, service in enumerate(("vision", "planner", "actuator")):
            counters = {f"{service}.counter{j}": 10 * j + i for j in range(n)}
            tel.log(Health(stamp=1.0 + i, k=i, service=service, state="ok", counters=counters))
        tel.close(compact=False)
        found[n] = _descriptors(rrd)
    assert found[80] == found[1]
    back = read_columns(
        tmp_path / "health80.rrd", "health/planner", ["counter_names", "counter_values"]
    )
    assert back["step"] == [1]
    names, values = back["counter_names"][0], back["counter_values"][0]
    assert dict(zip(names, values, strict=True)) == {
        f"planner.counter{j}": 10 * j + 1 for j in range(80)
    }


#: A process that writes 2,400 chunks of one scalar into a FileSink (warm-up), then 4,800
#: more, with COMPONENTS other components in the recording, the file closed and the next
#: part begun every 1,200 chunks when ROTATE (``Streams.rotate``); prints its RSS growth
#: over the 4,800, MB. argv: COMPONENTS ROTATE PATH.
_SINK_SCRIPT = r"""
import sys, numpy as np, psutil, rerun as rr
from services.recorder.telemetry import Streams, file_batcher
d, rotate, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
rec = rr.RecordingStream("seaservo", batcher_config=file_batcher(3600.0))
rec.set_sinks(rr.FileSink(path))
streams = Streams(file=rec, rrd=path)
rec.set_time("step", sequence=0)
rec.log("health/x", rr.AnyValues(**{f"c{i}": float(i) for i in range(d)}))
rec.flush()
p = psutil.Process()
def chunks(n0):
    for f in range(n0, n0 + 40):
        for e in range(60):
            steps = np.arange(10 * f, 10 * f + 10, dtype=np.int64)
            rec.send_columns(f"plots/e{e}", indexes=[rr.TimeColumn("step", sequence=steps)],
                             columns=rr.Scalars.columns(scalars=np.ones(10)))
        if rotate and (f + 1) % 20 == 0:
            streams.rotate()
    rec.flush()
chunks(0)
before = p.memory_info().rss
chunks(40)
chunks(80)
print((p.memory_info().rss - before) / 1e6)
"""


def _sink_growth_mb(tmp_path: Path, components: int, rotate: bool) -> float:
    """Return the RSS growth (MB) of :data:`_SINK_SCRIPT` run in a process of its own."""
    import subprocess
    import sys

    path = tmp_path / f"sink{components}-{int(rotate)}.rrd"
    done = subprocess.run(
        [sys.executable, "-c", _SINK_SCRIPT, str(components), str(int(rotate)), str(path)],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    return float(done.stdout.split()[-1])


def test_rerun_file_sink_memory_grows_with_chunks_times_components(tmp_path: Path) -> None:
    """The library's behaviour the recorder works around, measured in a process of its own:
    4,800 chunks of one scalar into a FileSink cost little with one other component in the
    recording, and ~28 KB each with 300 other components (measured: +339 MB over 12,000
    chunks): one row per chunk in each of their index columns. If this fails, a Rerun
    upgrade changed it, and the recorder's workaround may be revisited."""
    grown = {d: _sink_growth_mb(tmp_path, d, rotate=False) for d in (1, 300)}
    print("RSS growth over 4,800 chunks, MB, by components in the recording:", grown)
    assert grown[300] > 40.0  # ~75 B x 3 columns per component per chunk: ~90 MB
    assert grown[1] < 0.2 * grown[300]


def test_a_recording_written_in_parts_is_one_recording_with_every_row_after_close(
    tmp_path: Path,
) -> None:
    """With ``part_s``, the file's sink is closed and a new part begun every part_s s
    (docs/telemetry.md, "A 30-minute mission"); at a clean close the parts are merged into
    the one file and removed, and every row of every part is in it."""
    import time

    from rerun.chunk import RrdReader

    from common.messages import Health
    from seaservo.rrd import read_columns
    from services.recorder.telemetry import part_path, recording_files

    cfg = default_config()
    rrd = tmp_path / "recording.rrd"
    tel = Telemetry(cfg, open_stream(str(rrd), None, flush_s=0.1, part_s=0.3))
    for k in range(12):  # 1.2 s: 3 rotations or more
        # a new alarm each time: the counters are logged with every one (Telemetry.health)
        tel.log(Health(stamp=float(k), k=k, service="planner", state="degraded",
                       alarms=[f"alarm {k}"], counters={"k": k}))  # fmt: skip
        time.sleep(0.1)
    parts = list(tel.streams.parts)
    assert len(parts) >= 3 and all(Path(p).is_file() for p in parts)
    assert parts[0] == str(part_path(rrd, 1))
    assert recording_files(rrd) == [rrd, *map(Path, parts)]
    tel.streams.file.flush()  # type: ignore[union-attr]
    # the blueprint is sent once, with the first file: Rerun keeps memory for good at
    # every set_sinks that sends one (docs/telemetry.md, "The hour")
    assert [len(RrdReader(p).blueprints()) for p in parts[:-1]] == [0] * (len(parts) - 1)
    tel.close()
    assert rrd.is_file() and not any(Path(p).exists() for p in parts)
    assert recording_files(rrd) == [rrd]
    assert len(RrdReader(str(rrd)).blueprints()) == 1
    back = read_columns(rrd, "health/planner", ["alarms", "counter_values"])
    assert back["step"] == list(range(12))
    assert back["alarms"] == [[f"alarm {k}"] for k in range(12)]
    assert [v[0] for v in back["counter_values"]] == list(range(12))


def test_closing_a_part_frees_the_file_sinks_index_of_its_chunks(tmp_path: Path) -> None:
    """What the parts are for, in a process of its own: 4,800 chunks into a FileSink with
    300 other components in the recording, written as one file and as parts of 1,200
    chunks (``Streams.rotate``): the parts keep the growth to a small fraction."""
    grown = {rotate: _sink_growth_mb(tmp_path, 300, rotate) for rotate in (False, True)}
    print("RSS growth over 4,800 chunks, MB: one file, parts of 1,200 chunks:", grown)
    assert grown[False] > 40.0  # the control: one file grows (~90 MB)
    assert grown[True] < 0.2 * grown[False]
