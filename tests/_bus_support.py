"""Helpers for tests that watch the bus from outside the services."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from common.bus import Inbox

M = TypeVar("M")


def first_match(inbox: Inbox[M], pred: Callable[[M], bool], timeout: float = 2.0) -> M | None:
    """Return the first queued or arriving item of ``inbox`` for which ``pred`` holds,
    consuming the items before it; None if none came within ``timeout`` s.

    Zenoh keeps the order of messages on one key, not across keys or priorities: a message
    published before the one a test waited for may still arrive after it.
    """
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        item = inbox.get(timeout=min(left, 0.2))
        if item is not None and pred(item):
            return item
    return None
