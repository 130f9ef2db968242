"""Through a MAVLink router (a UDP relay standing in for mavproxy / mavlink-router):
the handshake works, a commanded control sequence drives the simulated vehicle along the
same trajectory as the nominal model, and no out-of-range or non-finite control ever
reaches the wire, whatever the caller passes in."""

from __future__ import annotations

import math
import threading
import time

import msgspec
import numpy as np
import pytest
from _mavlink_support import SwitchableClock, UdpRelay, make_config, polled
from hypothesis import example, given, settings
from hypothesis import strategies as st

from common.mavlink_io import dialect
from common.model import nominal_step
from services.actuator.mavlink_link import GUIDED_VELOCITY_TYPE_MASK, MavlinkLink
from services.simplant.vehicle import ArduSubVehicle


class _Sniffer:
    """Decodes every datagram the router forwards to the vehicle and checks its controls."""

    def __init__(self, u_bar: float, w_bar: float, r_bar: float) -> None:
        self.mav = dialect().MAVLink(None, 0, 0)
        self.mav.robust_parsing = True
        self.bounds = (u_bar, w_bar, r_bar)
        self.setpoints: list[tuple[float, float, float, float]] = []
        self.manual: list[tuple[int, int, int, int]] = []
        self.violations: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, data: bytes) -> None:
        with self.lock:
            for m in self.mav.parse_buffer(data) or ():
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    v = (m.vx, m.vy, m.vz, m.yaw_rate)
                    self.setpoints.append(v)
                    u, w, r = self.bounds
                    ok = (
                        all(math.isfinite(c) for c in v)
                        and abs(m.vx) <= u + 1e-6
                        and m.vy == 0.0
                        and abs(m.vz) <= w + 1e-6
                        and abs(m.yaw_rate) <= r + 1e-6
                        and m.type_mask == GUIDED_VELOCITY_TYPE_MASK
                    )
                    if not ok:
                        self.violations.append(f"set-point {v} mask {m.type_mask}")
                elif m.get_type() == "MANUAL_CONTROL":
                    mc = (m.x, m.y, m.z, m.r)
                    self.manual.append(mc)
                    ok = abs(m.x) <= 1000 and m.y == 0 and 0 <= m.z <= 1000 and abs(m.r) <= 1000
                    if not ok:
                        self.violations.append(f"manual {mc}")


def _routed(command_mode: str, clock: SwitchableClock | None = None):  # type: ignore[no-untyped-def]
    cfg = make_config(mavlink__command_mode=command_mode)
    kw = {} if clock is None else {"clock": clock}
    link = MavlinkLink(cfg.mavlink, cfg.limits, **kw)
    sniffer = _Sniffer(cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    relay = UdpRelay(link.local_address[1], tap=sniffer)
    vehicle = ArduSubVehicle(
        msgspec.structs.replace(cfg.vehicle, url=f"udpout:127.0.0.1:{relay.master_port}"), **kw
    )
    return cfg, link, relay, vehicle, sniffer


@pytest.mark.parametrize("command_mode", ["guided_velocity", "manual_control"])
def test_commanded_sequence_drives_the_vehicle_through_a_router(command_mode: str) -> None:
    clock = SwitchableClock()
    cfg, link, relay, vehicle, sniffer = _routed(command_mode, clock)
    dt = cfg.scenario.dt
    try:
        with relay:
            with polled(vehicle):
                link.handshake()
            x0 = list(cfg.scenario.x_in)
            vehicle.set_state(x0)
            t = clock.freeze()
            rng = np.random.default_rng(5)
            controls = rng.uniform(-1, 1, (120, 3)) * [0.2, 0.3, 0.3]  # 18 s of the input box
            x_mav, x_nom = list(x0), list(x0)
            sub = 5
            for V in controls:
                for _ in range(sub):
                    if _ == 0:
                        link.send_velocity(*V, now=t)
                    link.poll(now=t)
                    vehicle.poll(now=t, timeout_s=0.003)
                    x_mav = nominal_step(x_mav, vehicle.body_velocity(t), dt / sub)
                    vehicle.set_state(x_mav, now=t)
                    t += dt / sub
                    clock.set(t)
                x_nom = nominal_step(x_nom, V, dt)
            err = np.abs(np.array(x_mav) - np.array(x_nom))
            # the only differences: the first-order lag (tau = 0.2 s) and stick rounding
            assert err[:3].max() < 0.08 and err[3] < 0.1, err
            assert relay.forwarded > 100
            assert vehicle.armed
            n = len(sniffer.setpoints) if command_mode == "guided_velocity" else len(sniffer.manual)
            assert n >= len(controls)
            assert not sniffer.violations
    finally:
        link.endpoint.close()
        vehicle.close()


_wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1.0, max_value=1.0),
    st.sampled_from([0.2, -0.2, 0.3, -0.3, 0.2000001, 1e308, -1e-320]),
)


@pytest.mark.parametrize("command_mode", ["guided_velocity", "manual_control"])
def test_no_out_of_range_or_nonfinite_control_reaches_the_wire(command_mode: str) -> None:
    cfg, link, relay, vehicle, sniffer = _routed(command_mode)
    try:
        with relay, polled(vehicle):
            link.handshake()

            @settings(max_examples=300, deadline=None, database=None)
            @given(_wild, _wild, _wild)
            @example(math.nan, 0.0, 0.0)
            @example(0.1, math.inf, -math.inf)
            @example(5.0, -5.0, 1e300)
            def send(u: float, w: float, r: float) -> None:
                sent = link.send_velocity(u, w, r)
                assert all(math.isfinite(c) for c in sent)
                assert abs(sent[0]) <= cfg.limits.u_bar and abs(sent[1]) <= cfg.limits.w_bar
                assert abs(sent[2]) <= cfg.limits.r_bar
                if not all(math.isfinite(c) for c in (u, w, r)):
                    assert sent == (0.0, 0.0, 0.0)

            send()

            def relayed() -> int:
                with sniffer.lock:
                    return len(sniffer.setpoints) + len(sniffer.manual)

            sent = link.counters["commands_sent"]
            assert sent >= 200  # hypothesis may skip duplicate examples
            # Wait until the relay has drained (its count stops growing). A burst of 300
            # datagrams through a Python relay can overflow a loopback socket buffer, so
            # not every one arrives; each that does is inspected by the sniffer, and every
            # value the link sent was checked above.
            last, t_stable = -1, time.monotonic()
            while time.monotonic() - t_stable < 0.5 and relayed() < sent:
                if relayed() != last:
                    last, t_stable = relayed(), time.monotonic()
                time.sleep(0.02)
            assert relayed() >= 0.8 * sent, (relayed(), sent)
            assert vehicle.armed
        assert not sniffer.violations, sniffer.violations[:5]
        assert link.counters["nonfinite"] > 0 and link.counters["clamped"] > 0
    finally:
        link.endpoint.close()
        vehicle.close()
