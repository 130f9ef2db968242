"""The Zenoh key expressions of seaservo, and the one topic table of the system.

Owns the layout ``seaservo/<vehicle-id>/<service>/<topic>``: a key is named after the
service that publishes on it, so reading a key tells where the message is born. Every
service also declares the liveliness token ``seaservo/<vehicle-id>/alive/<service>``.

:data:`TOPICS` is the table of every topic: its publisher, message type, the services that
subscribe to it and the depth of each one's inbox (what a full inbox drops: the oldest),
who else reads it, and its Zenoh QoS. The key types (:func:`message_type_of`), each
service's subscriptions (:func:`subscribed_keys`), inbox sizes (:func:`inbox_depth`), the
publishers' QoS (:func:`qos_of`, used by ``common.bus``) and the docs' tables and picture
(:func:`topics_markdown`, :func:`topology_mermaid`; ``python -m common.keys --write-docs``)
all come from it. Nothing here does I/O at import time.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final, Literal

from common.messages import (
    Commands,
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
    "TOPICS",
    "Service",
    "Topic",
    "alive_key",
    "alive_pattern",
    "camera_key",
    "command_key",
    "estimate_key",
    "frame_key",
    "health_key",
    "health_pattern",
    "inbox_depth",
    "message_type_of",
    "plan_key",
    "power_key",
    "qos_of",
    "service_of_alive_key",
    "status_key",
    "subscribed_keys",
    "topic_of",
    "topics_markdown",
    "topology_mermaid",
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
    """Return the key of the commands sent over MAVLink: actuator -> telemetry;
    :class:`Commands` (a few steps' commands in one message)."""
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


@dataclass(frozen=True)
class Topic:
    """One topic of the system (a row of :data:`TOPICS`).

    ``publisher`` / ``name``: the key's service and topic parts ("*" for every service);
    ``message``: its type; ``subscribers``: the services that subscribe, each with the
    depth of its inbox (0: handled in Zenoh's callback, no inbox); a full inbox drops its
    oldest message and counts it; ``readers``: who else reads it (not a service);
    ``priority`` / ``congestion`` / ``express``: the publisher's Zenoh QoS; ``camera``:
    "zenoh" when it is subscribed to only with the Zenoh camera (``vision.source = "sim"``,
    unit tests), "" always; ``what``: one line for the docs.
    """

    publisher: str
    name: str
    message: type[Message]
    subscribers: tuple[tuple[str, int], ...]
    readers: str = ""
    priority: Literal["interactive_high", "interactive_low", "data", "data_low"] = "data"
    congestion: Literal["block", "drop"] = "block"
    express: bool = True
    camera: Literal["", "zenoh"] = ""
    what: str = ""

    @property
    def path(self) -> str:
        """The key after ``seaservo/<vehicle-id>/``: ``<publisher>/<name>``."""
        return (
            f"{self.publisher}/{self.name}" if self.publisher != "*" else f"<service>/{self.name}"
        )


#: The recorder's inbox for every small message (it logs all of them, drops none).
_RECORDER = 100_000
#: Frames go to small inboxes of their own: only the newest matter, a burst of images
#: must not crowd out the control messages or the memory.
_FRAMES = 64

TOPICS: Final[tuple[Topic, ...]] = (
    Topic("simplant", "frame", Frame, (("vision", 2), ("recorder", _FRAMES)),
          priority="data", congestion="drop", express=False, camera="zenoh",
          what="raw camera frames while vision asks"),
    Topic("simplant", "truth", Truth, (("recorder", _RECORDER),),
          readers="tests (never control)", priority="data_low",
          what="the simulated world's true state, once per step"),
    Topic("vision", "estimate", Estimate, (("planner", 16), ("recorder", _RECORDER)),
          priority="interactive_high", what="the pose estimate of a wake, or why none"),
    Topic("vision", "camera", PowerCommand, (("simplant", 16), ("recorder", _RECORDER)),
          priority="interactive_high",
          what="camera on / off requests to simplant (sent only with the Zenoh camera)"),
    Topic("vision", "frame", Frame, (("recorder", _FRAMES),),
          priority="data", congestion="drop", express=False,
          what="the frame of each wake, JPEG (the pilot's view)"),
    Topic("planner", "plan", Plan, (("actuator", 64), ("recorder", _RECORDER)),
          priority="interactive_high", what="the open-loop controls from k_start on"),
    Topic("planner", "power", PowerCommand, (("vision", 16), ("recorder", _RECORDER)),
          priority="interactive_high", what="wake / sleep commands to vision"),
    Topic("actuator", "command", Commands, (("planner", 0), ("recorder", _RECORDER)),
          readers="tests", priority="interactive_low",
          what="what the actuator sent over MAVLink, each step, a few steps a message (the "
               "planner: its step clock, until it has started or joined the mission)"),
    Topic("actuator", "status", VehicleStatus, (("planner", 0), ("recorder", _RECORDER)),
          readers="launcher, seaservo status", priority="data",
          what="the vehicle as the actuator sees it (armed, mode, engaged, link)"),
    Topic("*", "health", Health, (("recorder", _RECORDER),),
          readers="launcher, seaservo status", priority="data_low",
          what="each process's state, counters and alarms, every services.health_period_s (2 s)"),
)  # fmt: skip

_BY_KEY: Final[dict[tuple[str, str], Topic]] = {(t.publisher, t.name): t for t in TOPICS}


def topic_of(key: str) -> Topic:
    """Return the :class:`Topic` of a data key ``seaservo/<vid>/<service>/<topic>``.

    Raises ValueError for a key that is not part of the layout.
    """
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT:
        found = _BY_KEY.get((parts[2], parts[3])) or _BY_KEY.get(("*", parts[3]))
        if found is not None:
            return found
    raise ValueError(f"not a seaservo data key: {key!r}")


def inbox_depth(publisher: str, name: str, subscriber: str) -> int:
    """Return the depth of ``subscriber``'s inbox for topic ``publisher/name`` (KeyError
    for a service that does not subscribe to it)."""
    return dict(_BY_KEY[(publisher, name)].subscribers)[subscriber]


def qos_of(key: str) -> tuple[str, str, bool]:
    """Return the publisher QoS of ``key``: (priority, congestion control, express); the
    lowest priority, blocking, express for a key outside the table (a test's own)."""
    try:
        t = topic_of(key)
    except ValueError:
        return ("data_low", "block", True)
    return (t.priority, t.congestion, t.express)


def message_type_of(key: str) -> type[Message]:
    """Return the message type carried on ``key`` (any ``<service>/health`` is Health).

    Raises ValueError for a key that is not part of the layout.
    """
    return topic_of(key).message


def subscribed_keys(vehicle_id: str, service: str, *, zenoh_frames: bool = False) -> list[str]:
    """Return the data keys ``service`` subscribes to (for fault-injection tests and docs),
    from :data:`TOPICS`.

    ``zenoh_frames``: the camera goes over Zenoh (``vision.source = "sim"``); by default
    it comes as a stream, off the bus, and its topics are not subscribed to.
    """
    name = _name("service", service)
    return [
        _key(vehicle_id, t.publisher, t.name)
        for t in TOPICS
        if name in dict(t.subscribers)
        and t.publisher != "*"
        and (zenoh_frames or t.camera != "zenoh")
    ]


def topics_markdown() -> str:
    """Return the Markdown table of :data:`TOPICS` (docs/messages.md, docs/architecture.md)."""
    rows = [
        "| key (after `seaservo/<vehicle-id>/`) | message | publisher | subscribers (inbox depth)"
        " | also read by | QoS | what |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in TOPICS:
        subs = ", ".join(f"{s} ({d})" if d else f"{s} (callback)" for s, d in t.subscribers)
        qos = f"{t.priority}, {t.congestion}" + (", express" if t.express else "")
        when = " (Zenoh camera only)" if t.camera == "zenoh" else ""
        pub = "every service" if t.publisher == "*" else t.publisher
        rows.append(
            f"| `{t.path}` | `{t.message.__name__}` | {pub} | {subs} | {t.readers or '-'}"
            f" | {qos} | {t.what}{when} |"
        )
    rows.append(
        "| `alive/<service>` | liveliness token | every service | every service that depends"
        " on it | launcher | - | declared once the service is ready |"
    )
    return "\n".join(rows)


def topology_mermaid() -> str:
    """Return a Mermaid flowchart of the processes and the topics between them (the
    recorder's subscriptions and the health topic left out: it reads everything)."""
    lines = ["```mermaid", "flowchart LR"]
    for t in TOPICS:
        if t.publisher == "*":
            continue
        for sub, _depth in t.subscribers:
            if sub == "recorder":
                continue
            style = "-.->" if t.camera == "zenoh" else "-->"
            lines.append(f"    {t.publisher} {style}|{t.name}: {t.message.__name__}| {sub}")
    lines += [
        "    simplant ==>|camera: H.264 over RTP / RTSP| vision",
        "    actuator ==>|MAVLink 2| simplant",
        "```",
    ]
    return "\n".join(lines)


#: Markers of the generated blocks in the docs.
BEGIN, END = "<!-- topics: generated by python -m common.keys --write-docs -->", "<!-- /topics -->"
DOCS = ("docs/messages.md", "docs/architecture.md")


def docs_block(doc: str) -> str:
    """Return the generated block (with its markers) of ``doc``: the topic table, and in
    docs/architecture.md the picture above it."""
    body = topics_markdown()
    if doc.endswith("architecture.md"):
        body = topology_mermaid() + "\n\n" + body
    return f"{BEGIN}\n\n{body}\n\n{END}"


def _write_docs(root: str) -> list[str]:
    """Replace the generated block of each of :data:`DOCS` under ``root``; return them."""
    from pathlib import Path

    done = []
    for doc in DOCS:
        path = Path(root) / doc
        text = path.read_text(encoding="utf-8")
        head, sep, rest = text.partition(BEGIN)
        if not sep:
            raise SystemExit(f"{doc}: no {BEGIN} marker")
        _, sep2, tail = rest.partition(END)
        if not sep2:
            raise SystemExit(f"{doc}: no {END} marker")
        path.write_text(head + docs_block(doc) + tail, encoding="utf-8")
        done.append(doc)
    return done


if __name__ == "__main__":  # python -m common.keys [--write-docs]
    import sys

    if "--write-docs" in sys.argv[1:]:
        print("updated", ", ".join(_write_docs(".")))
    else:
        print(topics_markdown())
        print()
        print(topology_mermaid())
