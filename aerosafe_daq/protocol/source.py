"""YAML files read into plain Python data that remembers where every key and value was written.

Validation (pydantic) and the cross-file checks report a problem at a *path* such as
``("trials", 2, "sweep", "cough_cell", 1)``; :class:`Source` turns that path into the
``file:line:col`` of the text the user wrote. Nothing here knows what a protocol is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq, TaggedScalar
from ruamel.yaml.error import MarkedYAMLError, YAMLError

from ..errors import Problem, ProtocolError, snippet
from ..files import FileProblem, read_bounded

MAX_DEPTH = 64
MAX_NODES = 200_000
MAX_BYTES = 8 * 1024 * 1024

Path_ = tuple[Any, ...]


@dataclass
class Source:
    """A parsed YAML document and the 1-based position of each of its keys and values."""

    path: Path
    name: str  # how the file is named in messages: as the user wrote it
    data: Any
    values: dict[Path_, tuple[int, int]] = field(default_factory=dict)
    keys: dict[Path_, tuple[int, int]] = field(default_factory=dict)

    def where(self, loc: Path_, *, key: bool = False) -> tuple[int, int]:
        """The position of the deepest part of ``loc`` that exists in the document.

        Parts of ``loc`` that do not name a key or index of the data (pydantic adds union
        member and tag names) are skipped. With ``key=True`` a mapping member is located at
        its key rather than its value.
        """
        path = self.data_path(loc)
        if key and path in self.keys:
            return self.keys[path]
        for end in range(len(path), 0, -1):
            if path[:end] in self.values:
                return self.values[path[:end]]
        return self.values.get((), (1, 1))

    def data_path(self, loc: Path_) -> Path_:
        """``loc`` without the parts that do not exist in the document."""
        node, path = self.data, ()
        for part in loc:
            if _contains(node, part):
                node, path = node[part], path + (part,)
        return path

    def problem(self, loc: Path_, message: str, *, key: bool = False) -> Problem:
        line, col = self.where(loc, key=key)
        return Problem(self.name, line, col, message)

    def get(self, loc: Path_, default: Any = None) -> Any:
        """The raw value at ``loc``, or ``default`` when the path does not exist."""
        node = self.data
        for part in loc:
            if not _contains(node, part):
                return default
            node = node[part]
        return node


def _contains(node: Any, part: Any) -> bool:
    """Whether ``node[part]`` exists: a key of a mapping or an index of a list."""
    if isinstance(node, dict):
        return _has_key(node, part)
    return isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node)


def _has_key(mapping: dict, key: Any) -> bool:
    try:
        return key in mapping
    except TypeError:
        return False


def read_yaml(path: str | Path, name: str | None = None) -> Source:
    """Parse one YAML file; any problem reading it raises :class:`ProtocolError` at a line."""
    path = Path(path)
    name = name or str(path)
    try:
        raw = read_bounded(path, MAX_BYTES)
    except FileProblem as exc:
        raise ProtocolError([Problem(name, 1, 1, str(exc))]) from None
    return parse_yaml(raw, path, name)


def parse_yaml(raw: bytes | str, path: Path, name: str) -> Source:
    """Parse YAML text (bytes are checked to be UTF-8 first)."""
    if isinstance(raw, bytes):
        if len(raw) > MAX_BYTES:
            raise ProtocolError([Problem(name, 1, 1, f"file is larger than {MAX_BYTES} bytes")])
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            line, col = _position(raw, exc.start)
            raise ProtocolError([Problem(
                name, line, col,
                f"not a UTF-8 text file: byte 0x{raw[exc.start]:02x} cannot be decoded",
            )]) from None
    else:
        text = raw
    if "\x00" in text:
        line, col = _position(text, text.index("\x00"))
        raise ProtocolError([Problem(name, line, col, "not a text file: contains a NUL byte")])
    yaml = YAML(typ="rt", pure=True)
    try:
        document = yaml.load(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        what = exc.problem or exc.context or "invalid YAML"
        raise ProtocolError([Problem(name, line, col, f"YAML syntax error: {what}")]) from None
    except YAMLError as exc:
        position = getattr(exc, "position", None)
        line, col = _position(text, position) if isinstance(position, int) else (1, 1)
        reason = getattr(exc, "reason", None) or str(exc).splitlines()[0]
        raise ProtocolError([Problem(name, line, col, f"YAML error: {reason}")]) from None
    except RecursionError:
        raise ProtocolError([Problem(name, 1, 1, "YAML nesting is too deep")]) from None
    source = Source(path=path, name=name, data=None)
    if document is None:
        raise ProtocolError([Problem(name, 1, 1, "the file is empty")])
    source.data = _Converter(source).convert(document, (), 0, frozenset())
    return source


class _Converter:
    """ruamel round-trip nodes -> plain dict/list/scalars, recording 1-based marks."""

    def __init__(self, source: Source):
        self.source = source
        self.nodes = 0

    def fail(self, path: Path_, message: str) -> ProtocolError:
        line, col = self.source.values.get(path, (1, 1))
        return ProtocolError([Problem(self.source.name, line, col, message)])

    def convert(self, node: Any, path: Path_, depth: int, active: frozenset[int]) -> Any:
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise self.fail(path, f"document has more than {MAX_NODES} nodes (an alias bomb?)")
        if depth > MAX_DEPTH:
            raise self.fail(path, f"nesting deeper than {MAX_DEPTH} levels")
        if isinstance(node, (CommentedMap, CommentedSeq)):
            if id(node) in active:
                raise self.fail(path, "a YAML alias refers to itself")
            active = active | {id(node)}
        lc = getattr(node, "lc", None)
        if path == () and isinstance(getattr(lc, "line", None), int):
            self.source.values[()] = (lc.line + 1, (lc.col or 0) + 1)
        tag = getattr(getattr(node, "tag", None), "value", None)
        if tag is not None and isinstance(node, (TaggedScalar, CommentedMap, CommentedSeq)):
            raise self.fail(path, f"unknown YAML tag {snippet(tag)}: write the value "
                            "without it (durations are text such as \"3 s\")")
        if isinstance(node, CommentedMap):
            out: dict[Any, Any] = {}
            for key, value in node.items():
                plain_key = _plain_key(key)
                child = path + (plain_key,)
                self._mark(node, key, child)
                out[plain_key] = self.convert(value, child, depth + 1, active)
            return out
        if isinstance(node, CommentedSeq):
            items = []
            for index, value in enumerate(node):
                child = path + (index,)
                try:
                    line, col = node.lc.item(index)
                    self.source.values[child] = (line + 1, col + 1)
                except (KeyError, IndexError, TypeError, AttributeError):
                    self.source.values[child] = self.source.values.get(path, (1, 1))
                items.append(self.convert(value, child, depth + 1, active))
            return items
        return _plain_scalar(node)

    def _mark(self, node: CommentedMap, key: Any, child: Path_) -> None:
        parent = self.source.values.get(child[:-1], (1, 1))
        try:
            kl, kc = node.lc.key(key)
            self.source.keys[child] = (kl + 1, kc + 1)
        except (KeyError, IndexError, TypeError, AttributeError):  # merged (<<) keys have none
            self.source.keys[child] = parent
        try:
            vl, vc = node.lc.value(key)
            self.source.values[child] = (vl + 1, vc + 1)
        except (KeyError, IndexError, TypeError, AttributeError):
            self.source.values[child] = self.source.keys[child]


def _plain_scalar(value: Any) -> Any:
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    if isinstance(value, str):
        return str(value)
    return value  # dates, timestamps, bytes: left for validation to reject where wrong


def _plain_key(key: Any) -> Any:
    plain = _plain_scalar(key)
    try:
        hash(plain)
    except TypeError:
        return str(plain)
    if isinstance(plain, (str, int, float, bool)) or plain is None:
        return plain
    return str(plain)


def _position(text: bytes | str, offset: int) -> tuple[int, int]:
    newline = b"\n" if isinstance(text, bytes) else "\n"
    before = text[:offset]
    line = before.count(newline) + 1
    col = offset - (before.rfind(newline) + 1) + 1
    return line, col
