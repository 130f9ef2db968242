"""The Zenoh key expressions of seaservo: one function per key, and which message it carries.

Owns the layout ``seaservo/<vehicle-id>/<service>/<topic>``: a key is named after the
service that publishes on it, so reading a key tells where the message is born. Every
service also declares the liveliness token ``seaservo/<vehicle-id>/alive/<service>``.

==========================  ==============  =========  ===============================
key                         message         publisher  subscribers
==========================  ==============  =========  ===============================
simplant/frame              Frame           simplant   vision
simplant/truth              Truth           simplant   tests, telemetry (never control)
vision/estimate             Estimate        vision     planner
vision/camera               PowerCommand    vision     simplant (the camera source)
vision/frame                Frame (jpeg)    vision     recorder (the frame of each wake)
planner/plan                Plan            planner    actuator
planner/power               PowerCommand    planner    vision
actuator/command            Command         actuator   tests, telemetry
actuator/status             VehicleStatus   actuator   telemetry, tests
<service>/health            Health          each       launcher, telemetry
alive/<service>             (liveliness)    each       every service that depends on it
==========================  ==============  =========  ===============================

Nothing here does I/O.
"""

from __future__ import annotations

import re
from typing import Final, Literal

from common.messages import (
    Command,
    Estimate,
    Frame,
    Health,
    Message,
    Plan,
    PowerCommand,
    Truth,
    VehicleStatus,
)

__all__ = [
    "ROOT",
    "SERVICES",
    "Service",
    "alive_key",
    "alive_pattern",
    "camera_key",
    "command_key",
    "estimate_key",
    "frame_key",
    "health_key",
    "health_pattern",
    "message_type_of",
    "plan_key",
    "power_key",
    "service_of_alive_key",
    "status_key",
    "subscribed_keys",
    "truth_key",
    "wake_frame_key",
]

ROOT: Final = "seaservo"
Service = Literal["simplant", "vision", "planner", "actuator"]
#: The four services of the product, in start order.
SERVICES: Final[tuple[Service, ...]] = ("simplant", "vision", "planner", "actuator")

_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _name(what: str, value: str) -> str:
    """Return ``value`` if it is usable as one chunk of a key expression, else raise."""
    if _NAME.fullmatch(value) is None:
        raise ValueError(f"{what} {value!r} must be 1-64 of [A-Za-z0-9_-]")
    return value


def _key(vehicle_id: str, service: str, topic: str) -> str:
    return f"{ROOT}/{_name('vehicle id', vehicle_id)}/{_name('service', service)}/{topic}"


def frame_key(vehicle_id: str) -> str:
    """Return the key of camera frames: simplant (or a camera) -> vision; :class:`Frame`."""
    return _key(vehicle_id, "simplant", "frame")


def truth_key(vehicle_id: str) -> str:
    """Return the key of simulated ground truth: simplant -> tests, telemetry; :class:`Truth`."""
    return _key(vehicle_id, "simplant", "truth")


def estimate_key(vehicle_id: str) -> str:
    """Return the key of pose estimates: vision -> planner; :class:`Estimate`."""
    return _key(vehicle_id, "vision", "estimate")


def wake_frame_key(vehicle_id: str) -> str:
    """Return the key of the frame vision processed at a wake (JPEG, for the pilot and the
    recorder): vision -> recorder; :class:`Frame`."""
    return _key(vehicle_id, "vision", "frame")


def camera_key(vehicle_id: str) -> str:
    """Return the key of camera on/off requests: vision -> simplant; :class:`PowerCommand`."""
    return _key(vehicle_id, "vision", "camera")


def plan_key(vehicle_id: str) -> str:
    """Return the key of plans: planner -> actuator; :class:`Plan`."""
    return _key(vehicle_id, "planner", "plan")


def power_key(vehicle_id: str) -> str:
    """Return the key of wake / sleep commands: planner -> vision; :class:`PowerCommand`."""
    return _key(vehicle_id, "planner", "power")


def command_key(vehicle_id: str) -> str:
    """Return the key of the commands sent over MAVLink: actuator -> telemetry; :class:`Command`."""
    return _key(vehicle_id, "actuator", "command")


def status_key(vehicle_id: str) -> str:
    """Return the key of the vehicle status: actuator -> planner, telemetry; VehicleStatus."""
    return _key(vehicle_id, "actuator", "status")


def health_key(vehicle_id: str, service: str) -> str:
    """Return the key of ``service``'s health: it -> launcher, telemetry; :class:`Health`."""
    return _key(vehicle_id, service, "health")


def health_pattern(vehicle_id: str) -> str:
    """Return the key expression matching every service's health key."""
    return f"{ROOT}/{_name('vehicle id', vehicle_id)}/*/health"


def alive_key(vehicle_id: str, service: str) -> str:
    """Return the liveliness token key of ``service``: ``seaservo/<id>/alive/<service>``."""
    return f"{ROOT}/{_name('vehicle id', vehicle_id)}/alive/{_name('service', service)}"


def alive_pattern(vehicle_id: str) -> str:
    """Return the key expression matching every service's liveliness token."""
    return f"{ROOT}/{_name('vehicle id', vehicle_id)}/alive/*"


def service_of_alive_key(key: str) -> str:
    """Return the service named by a liveliness key ``seaservo/<id>/alive/<service>``.

    Raises ValueError for a key of another shape.
    """
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return _name("service", parts[3])


_TOPIC_TYPES: Final[dict[tuple[str, str], type[Message]]] = {
    ("simplant", "frame"): Frame,
    ("simplant", "truth"): Truth,
    ("vision", "estimate"): Estimate,
    ("vision", "camera"): PowerCommand,
    ("vision", "frame"): Frame,
    ("planner", "plan"): Plan,
    ("planner", "power"): PowerCommand,
    ("actuator", "command"): Command,
    ("actuator", "status"): VehicleStatus,
}


def message_type_of(key: str) -> type[Message]:
    """Return the message type carried on ``key`` (any ``<service>/health`` is Health).

    Raises ValueError for a key that is not part of the layout.
    """
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT:
        if parts[3] == "health":
            return Health
        found = _TOPIC_TYPES.get((parts[2], parts[3]))
        if found is not None:
            return found
    raise ValueError(f"not a seaservo data key: {key!r}")


def subscribed_keys(vehicle_id: str, service: str, *, zenoh_frames: bool = False) -> list[str]:
    """Return the data keys ``service`` subscribes to (for fault-injection tests and docs).

    ``zenoh_frames``: vision takes simplant's raw frames over Zenoh (``vision.source =
    "sim"``); by default its frames come as a camera stream, off the bus.
    """
    table: dict[str, list[str]] = {
        "simplant": [camera_key(vehicle_id)],
        "vision": [power_key(vehicle_id)] + ([frame_key(vehicle_id)] if zenoh_frames else []),
        "planner": [estimate_key(vehicle_id)],  # not actuator/status: unused there
        "actuator": [plan_key(vehicle_id)],
    }
    return table.get(_name("service", service), [])
