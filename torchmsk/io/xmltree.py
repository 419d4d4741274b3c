"""A small XML element tree that remembers line numbers, for error messages that point into files.

OpenSim files (.osim models, ExternalLoads, tool setups) are read through :func:`parse_xml`; every
:class:`Node` knows its tag, attributes, text, children and the line it starts on, and
:meth:`Node.where` names it the way a user finds it in the file.
"""
from __future__ import annotations

import math
import os
import xml.parsers.expat
from dataclasses import dataclass, field

from ..errors import ModelError


@dataclass
class Node:
    tag: str
    attrib: dict[str, str]
    line: int
    file: str
    parent: "Node | None" = None
    children: list["Node"] = field(default_factory=list)
    _text: list[str] = field(default_factory=list)

    @property
    def text(self) -> str:
        return "".join(self._text).strip()

    @property
    def name(self) -> str | None:
        return self.attrib.get("name")

    def find(self, tag: str) -> "Node | None":
        """The first child with this tag, or None."""
        for c in self.children:
            if c.tag == tag:
                return c
        return None

    def findall(self, tag: str) -> list["Node"]:
        return [c for c in self.children if c.tag == tag]

    def path(self) -> str:
        parts = []
        node: Node | None = self
        while node is not None:
            parts.append(f"{node.tag}[{node.name}]" if node.name else node.tag)
            node = node.parent
        return "/".join(reversed(parts))

    def where(self) -> str:
        """``file:line (Element path)`` for messages."""
        return f"{self.file}:{self.line} ({self.path()})"

    def error(self, message: str) -> ModelError:
        return ModelError(f"{self.where()}: {message}")

    # -- typed values ---------------------------------------------------------------------------
    def child_text(self, tag: str, default: str | None = None) -> str | None:
        c = self.find(tag)
        return default if c is None else c.text

    def floats(self, tag: str, n: int | None = None, default: list[float] | None = None, *,
               allow_inf: bool = False) -> list[float]:
        """Whitespace-separated numbers of child ``tag`` (exactly ``n`` of them when given);
        NaN is an error, and so is ±inf unless ``allow_inf`` (a coordinate's open range)."""
        c = self.find(tag)
        if c is None:
            if default is None:
                raise self.error(f"missing <{tag}>")
            return list(default)
        try:
            values = [float(v) for v in c.text.split()]
        except ValueError:
            raise c.error(f"expected numbers in <{tag}>, got {c.text!r}") from None
        if n is not None and len(values) != n:
            raise c.error(f"expected {n} numbers in <{tag}>, got {len(values)}: {c.text!r}")
        if any(math.isnan(v) or (math.isinf(v) and not allow_inf) for v in values):
            raise c.error(f"<{tag}> must hold finite numbers, got {c.text!r}")
        return values

    def float(self, tag: str, default: float | None = None) -> float:
        if self.find(tag) is None and default is not None:
            return default
        return self.floats(tag, 1)[0]

    def bool(self, tag: str, default: bool) -> bool:
        c = self.find(tag)
        if c is None or c.text == "":
            return default
        value = c.text.lower()
        if value not in ("true", "false", "1", "0"):
            raise c.error(f"expected true/false in <{tag}>, got {c.text!r}")
        return value in ("true", "1")


def parse_xml(path: str | os.PathLike) -> Node:
    """Parse an XML file into a :class:`Node` tree; a malformed file raises ModelError with its line."""
    path = os.fspath(path)
    parser = xml.parsers.expat.ParserCreate()
    stack: list[Node] = []
    root: list[Node] = []

    def start(tag, attrib):
        node = Node(tag, dict(attrib), parser.CurrentLineNumber, path,
                    parent=stack[-1] if stack else None)
        if stack:
            stack[-1].children.append(node)
        else:
            root.append(node)
        stack.append(node)

    def end(tag):
        stack.pop()

    def chars(data):
        if stack:
            stack[-1]._text.append(data)

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except xml.parsers.expat.ExpatError as e:
        raise ModelError(f"{path}:{e.lineno}: malformed XML ({xml.parsers.expat.errors.messages.get(e.code, e)}, "
                         f"line {e.lineno}, column {e.offset}); fix the file or re-save it from OpenSim") from None
    except (LookupError, ValueError) as e:      # an unknown encoding in the XML declaration
        raise ModelError(f"{path}:1: cannot decode the XML ({e}); save it as UTF-8") from None
    except OSError as e:
        raise ModelError(f"cannot read {path}: {e}") from None
    if not root:
        raise ModelError(f"{path}: empty XML document")
    return root[0]
