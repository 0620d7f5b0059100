"""Values as a JSON file gives them back: what a record written now compares equal to once read again."""

from __future__ import annotations

import json
from typing import Any


def canonical_json(value: Any) -> Any:
    """The JSON round trip of ``value``: tuples become lists, int keys strings, dict keys sorted. TypeError
    for a value JSON cannot hold."""
    return json.loads(json.dumps(value, sort_keys=True))


def same_json(a: Any, b: Any) -> bool:
    """Equal as JSON (tuples and lists alike, int and str keys alike)."""
    return canonical_json(a) == canonical_json(b)
