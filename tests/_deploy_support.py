"""The runnable steps of docs/deploy.md, for the tests that follow that document.

docs/deploy.md marks each block a user runs with an info string ``bash deploy:HOST:STEP``
(HOST: ``all``, ``trusted``, ``vehicle``, ``topside``, ``machine``). :func:`doc_steps`
returns them by ``HOST:STEP``, dedented, as the document has them; :func:`expanded_argv`
shows which command line a block runs, with the document's default variables.
"""

from __future__ import annotations

import re
import subprocess
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "deploy.md"

_FENCE = re.compile(r"^(?P<indent>[ \t]*)```bash deploy:(?P<host>[a-z]+):(?P<step>[a-z-]+)[ \t]*$")


def doc_steps(doc: Path = DOC) -> dict[str, str]:
    """Return ``{"HOST:STEP": bash text}`` of every marked block of ``doc``, in order.

    Raises ValueError for a step marked twice or a block that is not closed.
    """
    lines = doc.read_text(encoding="utf-8").splitlines()
    steps: dict[str, str] = {}
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        i += 1
        if m is None:
            continue
        name = f"{m['host']}:{m['step']}"
        if name in steps:
            raise ValueError(f"{doc}: step {name} is marked twice")
        body: list[str] = []
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i])
            i += 1
        if i == len(lines):
            raise ValueError(f"{doc}: the block of {name} is not closed")
        i += 1
        steps[name] = textwrap.dedent("\n".join(body)) + "\n"
    return steps


def expanded_argv(block: str, variables: str) -> list[list[str]]:
    """Return the command lines that ``runuser`` would run in ``block`` after the
    ``variables`` block, each prefixed with its user (``[user, argv...]``), without running
    anything: ``runuser`` is replaced by a shell function that prints its arguments.

    The environment holds no SEASERVO_* variable, so the document's defaults apply.
    """
    shim = 'runuser() { printf "%s\\0" "$2" "${@:4}"; printf "\\n"; }\n'
    proc = subprocess.run(
        ["bash", "-c", shim + variables + block],
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/root", "PWD": "/"},
        cwd="/",
    )
    return [line.split("\0")[:-1] for line in proc.stdout.splitlines() if line]
