"""Field paths into decoded messages: ``pose.position.x``, ``data[0]``, ``/hall:data[0]``.

A path is a tuple of steps, each a field name (str) or an index (int).  ``a.b[2].c`` and the
older dotted form ``a.b.2.c`` give the same steps.  ``TOPIC:FIELD`` names a topic too; a topic
starts with ``/`` (ROS names do) or is any text before the first ``:`` when a field follows.
"""

from __future__ import annotations

import re

from ..errors import InputError

__all__ = ["parse_path", "format_path", "split_topic", "match_path"]

_STEP = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def parse_path(text, what="field path"):
    """The steps of a field path (``pose.position.x`` -> ``("pose", "position", "x")``)."""
    text = str(text).strip()
    steps, pos = [], 0
    while pos < len(text):
        if text[pos] == "." and steps and pos + 1 < len(text):
            pos += 1
        m = _STEP.match(text, pos)
        if m is None:
            raise InputError(f"{what} {text!r}: expected names and [index] joined by '.', e.g. data[0]")
        name, index = m.groups()
        steps.append(int(index) if index is not None else (int(name) if name.isdigit() else name))
        pos = m.end()
    if not steps:
        raise InputError(f"{what}: empty")
    return tuple(steps)


def format_path(steps):
    """The text of a path: names joined by ``.``, indices as ``[i]``."""
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def split_topic(text):
    """``(topic, field)`` of ``TOPIC:FIELD``; topic None when the text names a field only."""
    text = str(text).strip()
    if ":" in text:
        topic, field = text.rsplit(":", 1)
        if topic and field:
            return topic, field
    return None, text


def match_path(name, paths):
    """The path among ``paths`` (tuples) that ``name`` means, else None.

    Exact first, else ignoring case, else the one path whose last steps are the name's
    (``A_x`` finds ``hall.A_x``); an ambiguous match is no match.
    """
    want = parse_path(name)
    if want in paths:
        return want
    low = tuple(s.lower() if isinstance(s, str) else s for s in want)

    def lower(p):
        return tuple(s.lower() if isinstance(s, str) else s for s in p)

    for hits in (
        [p for p in paths if lower(p) == low],
        [p for p in paths if len(p) > len(low) and lower(p)[-len(low) :] == low],
    ):
        if len(hits) == 1:
            return hits[0]
    return None
