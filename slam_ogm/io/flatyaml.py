"""The flat YAML of ROS map_server files: `key: scalar` and `key: [a, b, c]` lines, comments, nothing nested.

A full YAML library would accept far more than map_server does; this reads exactly that
subset and says in one line, with the line number, what is wrong with anything else.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.errors import UserError


@dataclass(frozen=True)
class YamlEntry:
    raw: str | list[str]  # a scalar's text (quotes removed) or the items of a [flow, list]
    line: int
    quoted: bool = False


_KEY_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*)[ \t]*:(?:[ \t]+(.*))?$")
NUMBER_RE = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_BARE_SAFE_RE = re.compile(r"^[A-Za-z0-9_./][A-Za-z0-9_./+-]*$")
_DOUBLE_QUOTED_RE = re.compile(r'"((?:[^"\\]|\\.)*)"')
_SINGLE_QUOTED_RE = re.compile(r"'((?:[^']|'')*)'")
_COMMENT_RE = re.compile(r"(?:^|[ \t])#.*$")


def _parse_scalar(text: str, where: str) -> tuple[str, bool, str]:
    """(value, quoted, rest of the text after a quoted value)."""
    if text[:1] == '"':
        m = _DOUBLE_QUOTED_RE.match(text)
        if not m:
            raise UserError(f"{where}: unterminated quoted string {text}")
        body = re.sub(r"\\(.)", lambda c: {"n": "\n", "t": "\t"}.get(c.group(1), c.group(1)), m.group(1))
        return body, True, text[m.end():]
    if text[:1] == "'":
        m = _SINGLE_QUOTED_RE.match(text)
        if not m:
            raise UserError(f"{where}: unterminated quoted string {text}")
        return m.group(1).replace("''", "'"), True, text[m.end():]
    return _COMMENT_RE.sub("", text).strip(), False, ""


def parse_flat_yaml(text: str, source: str = "<yaml>") -> dict[str, YamlEntry]:
    """Parse the one-level `key: value` YAML of map_server files.

    Values are scalars (quoted or not) or flow lists `[a, b, c]`; comments and `---`
    are allowed. Nested mappings, block lists and duplicate keys are errors.
    """
    entries: dict[str, YamlEntry] = {}
    for lineno, line in enumerate(text.lstrip("\ufeff").splitlines(), start=1):
        where = f"{source}:{lineno}"
        stripped = line.strip()
        if not stripped or stripped.startswith("#") or stripped in ("---", "..."):
            continue
        if line[0] in " \t":
            raise UserError(f"{where}: nested YAML is not supported in a map file: {stripped!r}")
        m = _KEY_RE.match(line.rstrip())
        if not m:
            raise UserError(f"{where}: expected 'key: value', got {stripped!r}")
        key, value = m.group(1), (m.group(2) or "").strip()
        if key in entries:
            raise UserError(f"{where}: duplicate key {key!r} (first on line {entries[key].line})")
        if value.startswith("["):
            value = _COMMENT_RE.sub("", value).strip()
            if not value.endswith("]"):
                raise UserError(f"{where}: unterminated list for {key!r}: {value}")
            inner = value[1:-1].strip()
            items = [_parse_scalar(s.strip(), where)[0] for s in inner.split(",")] if inner else []
            entries[key] = YamlEntry(items, lineno)
            continue
        raw, quoted, rest = _parse_scalar(value, where)
        if rest.strip() and not (rest[:1] in " \t" and rest.lstrip().startswith("#")):
            raise UserError(f"{where}: unexpected text after the quoted value of {key!r}: {rest.strip()!r}")
        entries[key] = YamlEntry(raw, lineno, quoted)
    return entries


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"cannot write non-finite number {value} to a map YAML")
        return repr(float(value))
    text = str(value)
    if _BARE_SAFE_RE.match(text) and not NUMBER_RE.match(text) and text.lower() not in (
            "true", "false", "yes", "no", "null", "on", "off", "~"):
        return text
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return '"' + escaped + '"'


def dump_flat_yaml(fields: dict[str, Any]) -> str:
    """The inverse of `parse_flat_yaml` for scalars and lists of scalars."""
    lines = []
    for key, value in fields.items():
        if isinstance(value, (list, tuple)):
            lines.append(f"{key}: [{', '.join(_yaml_scalar(v) for v in value)}]")
        else:
            lines.append(f"{key}: {_yaml_scalar(value)}")
    return "\n".join(lines) + "\n"
