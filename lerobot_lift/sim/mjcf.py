"""Small helpers to write MJCF procedurally with ``xml.etree`` (no asset files, no downloads)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from typing import Any


def fmt(value: Any) -> str:
    """Format an attribute value the way MJCF expects (space-separated numbers, lowercase booleans)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, str):
        return value
    if isinstance(value, Iterable):
        return " ".join(fmt(v) for v in value)
    return str(value)


def sub(parent: ET.Element, tag: str, **attrs: Any) -> ET.Element:
    """Append a child element; ``None`` attributes are skipped and ``class_`` maps to ``class``."""
    clean = {}
    for key, value in attrs.items():
        if value is None:
            continue
        clean[key.rstrip("_")] = fmt(value)
    return ET.SubElement(parent, tag, clean)


def section(root: ET.Element, tag: str) -> ET.Element:
    """Return the top-level section ``tag`` of ``root``, creating it on first use."""
    found = root.find(tag)
    return found if found is not None else ET.SubElement(root, tag)


def to_string(root: ET.Element) -> str:
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
