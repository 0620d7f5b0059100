"""Sample unit ids: one place that builds and reads them.

A unit is one (scene, reference view) of a dataset, every light of it together: the thing a label split
labels and a sample's ``unit_id`` names. Its id is ``"scene/%08d"``: the scene name, "/", the reference view
zero-padded to 8 digits. A scene name may itself hold "/" (Tanks and Temples' ``"intermediate/Family"``): the
reference view is what follows the last "/". :func:`parse_unit` accepts exactly what :func:`unit_id` writes.
"""

from __future__ import annotations

import re

_UNIT_ID = re.compile(r"(?P<scene>.+)/(?P<ref>[0-9]{8,})")


def unit_id(scene: str, ref: int) -> str:
    """The id of (``scene``, reference view ``ref``): ``"scene/%08d"``. ValueError for an empty scene or ref < 0."""
    if not scene or ref < 0:
        raise ValueError(f"a unit needs a scene name and a reference view >= 0, got {scene!r} and {ref!r}")
    return f"{scene}/{ref:08d}"


def parse_unit(text: str) -> tuple[str, int]:
    """(scene, reference view) of a unit id; ValueError naming the id if it is not what :func:`unit_id` writes."""
    match = _UNIT_ID.fullmatch(text) if isinstance(text, str) else None
    if match is None or f"{int(match['ref']):08d}" != match["ref"]:
        raise ValueError(f"unit id {text!r} is not 'scene/%08d' (scene name, '/', 8-digit reference view)")
    return match["scene"], int(match["ref"])
