"""The architecture stays as docs/architecture.md draws it (the import layers themselves are
import-linter's contracts in pyproject.toml, run by `make lint`): one topic table behind the
docs and the inboxes, and the one-process loop the only place that combines services."""

from __future__ import annotations

import ast
from pathlib import Path

from common import keys

REPO = Path(__file__).resolve().parent.parent


def _imports(path: Path) -> set[str]:
    """Return the absolute module names ``path`` imports (anywhere in the file)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def test_the_docs_topic_tables_are_generated_from_the_topic_table() -> None:
    for doc in keys.DOCS:
        text = (REPO / doc).read_text(encoding="utf-8")
        assert keys.docs_block(doc) in text, f"{doc} is stale: python -m common.keys --write-docs"


def test_every_topic_a_service_subscribes_to_is_in_the_table_with_its_inbox() -> None:
    vid = "rov1"
    for service in ("simplant", "vision", "planner", "actuator"):
        for key in keys.subscribed_keys(vid, service, zenoh_frames=True):
            topic = keys.topic_of(key)
            assert service in dict(topic.subscribers), (service, key)
    # no inbox of a service has a size of its own: each comes from the table
    for path in sorted((REPO / "services").rglob("service.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "Inbox":
                size = next((kw.value for kw in node.keywords if kw.arg == "maxsize"), None)
                assert not isinstance(size, ast.Constant), f"{path.name}: Inbox sized by hand"


def test_only_the_loop_wing_combines_the_services() -> None:
    """A module of the seaservo package outside the wing (seaservo/loop) and the CLI uses at
    most one service's modules; the wing is where they meet."""
    for path in sorted((REPO / "seaservo").glob("*.py")):
        if path.name in ("cli.py", "__init__.py"):
            continue
        services = {m.split(".")[1] for m in _imports(path) if m.startswith("services.")}
        assert len(services) <= 1, f"{path.name} combines {sorted(services)}: seaservo/loop's job"
    wing = set().union(*(_imports(p) for p in (REPO / "seaservo" / "loop").glob("*.py")))
    assert {m.split(".")[1] for m in wing if m.startswith("services.")} >= {
        "planner",
        "actuator",
        "simplant",
        "vision",
        "recorder",
    }


#: The config sections each service reads: its own, the model's (scenario, limits, ...),
#: and the shared ones (bus, services, stream). docs/architecture.md "Config".
SECTIONS_READ = {
    "vision": {"vision", "camera", "target", "stream", "scenario", "bus", "services"},
    "simplant": {
        "simplant", "vehicle", "camera", "target", "water", "disturbance", "limits",
        "scenario", "bus", "services",
    },
    "planner": {
        "planner", "mpc", "cost", "trigger", "estimator", "disturbance", "limits", "camera",
        "target",
        "scenario", "bus", "services",
    },
    "actuator": {"actuator", "mavlink", "limits", "scenario", "bus", "services"},
    "recorder": {
        "recorder", "stream", "camera", "target", "cost", "limits", "scenario", "bus",
        "services",
    },
}  # fmt: skip


def test_each_service_reads_its_own_config_sections_and_the_shared_ones() -> None:
    from common.config import Config

    sections = set(Config.__struct_fields__)
    for service, allowed in SECTIONS_READ.items():
        read: set[str] = set()
        for path in sorted((REPO / "services" / service).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if not (isinstance(node, ast.Attribute) and node.attr in sections):
                    continue
                owner = node.value
                name = owner.id if isinstance(owner, ast.Name) else getattr(owner, "attr", "")
                if name == "cfg":
                    read.add(node.attr)
        assert read <= allowed, f"{service} reads {sorted(read - allowed)} of another service"
        assert read, service
