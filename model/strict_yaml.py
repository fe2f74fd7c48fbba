"""Reading the YAML files users write (robot descriptions, training recipes), strictly and cheaply.

``yaml.safe_load`` builds only plain data, but it still lets through what a hand-written config
should not contain: a key given twice (the last one silently wins, so a typo can widen a joint
limit), ``010`` read as the octal number 8 (YAML 1.1), ``1:30`` read as the base-60 number 90,
an alias bomb (~1 KB of nested ``*a`` references that expand to billions of values in whatever
walks the result), nesting deep enough to exhaust Python's recursion, and files of any size.
``StrictLoader`` (a ``yaml.SafeLoader``) refuses all of these while it composes the document,
and ``load_yaml_file`` adds a size cap and a UTF-8 check. Every problem is an ``InputError``
of one line: the file, the line and column, where in the document (``joints[2] (name
'neck_pan')``) and what was expected.

Anchors and aliases themselves are allowed: the document may expand to at most
``MAX_EXPANDED_NODES`` values, counted with aliases expanded, which a config never approaches
(a 14-joint robot has about 400) and which bounds the work of every consumer; a document
stops being read as soon as it passes that count.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from speechact.errors import InputError

# Pure-Python PyYAML parses dense YAML at roughly 50-150 kB/s (libyaml's CSafeLoader is not used:
# deep nesting crashes it), so the caps bound the work to about a second. A robot description
# is ~5 kB and ~400 values, a training recipe ~2 kB.
MAX_FILE_BYTES = 256 * 1024
MAX_EXPANDED_NODES = 20_000  # values in the document with every alias expanded
MAX_DEPTH = 64  # nesting of mappings and sequences

INT_TAG = "tag:yaml.org,2002:int"
FLOAT_TAG = "tag:yaml.org,2002:float"


class StrictYamlError(yaml.MarkedYAMLError):
    """A document that YAML accepts but a config must not contain (see the module docstring)."""


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate keys, octal and base-60 numbers, recursive
    aliases, documents that expand past ``MAX_EXPANDED_NODES`` and nesting past ``MAX_DEPTH``."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self._size: dict[int, int] = {}  # id(node) -> values under it, aliases expanded
        self._parent: dict[int, tuple[yaml.Node | None, Any]] = {}  # id(node) -> (parent, index)
        self._stack: list[tuple[yaml.Node | None, Any]] = []  # (parent, index) of nodes being composed
        # Values so far, aliases expanded: each node counts 1 when composed, each alias the size
        # of what it refers to. It ends as the root's expanded size, so it can stop a file early.
        self._expanded = 0

    # -- composing: depth, alias expansion, duplicate keys ------------------------------------

    def compose_node(self, parent, index):
        """PyYAML's hook, plus: refuse recursive aliases, nesting over MAX_DEPTH and documents
        that expand past MAX_EXPANDED_NODES values (``StrictYamlError`` at the node)."""
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            target = self.anchors.get(event.anchor)
            if target is not None and id(target) not in self._size:
                raise StrictYamlError(
                    problem=f"alias *{event.anchor} refers to a node that contains it (a recursive "
                    "structure); a config must be a tree",
                    problem_mark=event.start_mark,
                )
            node = super().compose_node(parent, index)
            self._count(self._size[id(node)], event.start_mark)
            return node
        if len(self._stack) >= MAX_DEPTH:
            raise StrictYamlError(
                problem=f"nested more than {MAX_DEPTH} levels deep", problem_mark=self.peek_event().start_mark
            )
        self._stack.append((parent, index))
        try:
            node = super().compose_node(parent, index)
        finally:
            self._stack.pop()
        self._parent[id(node)] = (parent, index)
        if isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        elif isinstance(node, yaml.SequenceNode):
            children = node.value
        else:
            children = []
        self._size[id(node)] = 1 + sum(self._size[id(c)] for c in children)
        self._count(1, node.start_mark)
        return node

    def _count(self, values: int, mark) -> None:
        self._expanded += values
        if self._expanded > MAX_EXPANDED_NODES:
            raise StrictYamlError(
                problem=f"the document expands to more than {MAX_EXPANDED_NODES} values (aliases "
                "expanded); a config needs far fewer",
                problem_mark=mark,
            )

    def compose_mapping_node(self, anchor):
        """PyYAML's hook, plus: refuse a key that appears twice in one mapping, naming both places."""
        node = super().compose_mapping_node(anchor)
        seen: dict[tuple[str, str], yaml.Node] = {}
        for key, _ in node.value:
            if not isinstance(key, yaml.ScalarNode):
                continue
            k = (key.tag, key.value)
            if k in seen:
                first = seen[k].start_mark
                # self._stack holds (parent, index) from the top level down to this mapping.
                nodes = [parent for parent, _ in self._stack[2:]] + [node]
                where = _describe(list(zip(nodes, [index for _, index in self._stack[1:]])))
                raise StrictYamlError(
                    problem=f"key {key.value!r} appears twice in {where} (first at line {first.line + 1}, "
                    f"column {first.column + 1}); each key may appear once",
                    problem_mark=key.start_mark,
                )
            seen[k] = key
        return node

    # -- constructing: numbers whose YAML 1.1 reading is a trap -------------------------------

    def construct_yaml_int(self, node):
        """PyYAML's int, but a base-60 (``1:30``) or leading-zero octal (``010``) number is refused."""
        text = node.value.replace("_", "")
        digits = text.lstrip("+-")
        value = super().construct_yaml_int(node)
        if ":" in digits:
            self._refuse(node, f"{node.value} is a base-60 number in YAML 1.1 (= {value})")
        if len(digits) > 1 and digits[0] == "0" and digits[1] not in "xXbB":
            self._refuse(node, f"{node.value} has a leading zero, which YAML 1.1 reads as octal (= {value})")
        return value

    def construct_yaml_float(self, node):
        """PyYAML's float, but a base-60 number (``1:30.5``) is refused."""
        if ":" in node.value:
            value = super().construct_yaml_float(node)
            self._refuse(node, f"{node.value} is a base-60 number in YAML 1.1 (= {value})")
        return super().construct_yaml_float(node)

    def _refuse(self, node, what: str) -> None:
        raise StrictYamlError(
            problem=f"{self.describe(node)}: {what}; write the number without it, or quote it for text",
            problem_mark=node.start_mark,
        )

    def describe(self, node) -> str:
        """Where a composed ``node`` sits: ``joints[2] (name 'neck_pan'), key 'id'``."""
        chain = []
        while id(node) in self._parent:
            parent, index = self._parent[id(node)]
            if parent is None:
                break
            chain.append((node, index))
            node = parent
        return _describe(chain[::-1])


def _describe(chain: list[tuple[yaml.Node, Any]]) -> str:
    """chain: (node, index in its parent) from the top level down. A last mapping key is named
    as ``key 'k'``; sequence items by index and, when they have one, their ``name``."""
    parts: list[str] = []
    key = None
    for i, (node, index) in enumerate(chain):
        if isinstance(index, yaml.ScalarNode):
            if i == len(chain) - 1 and not isinstance(node, (yaml.MappingNode, yaml.SequenceNode)):
                key = index.value
            else:
                parts.append(("." if parts else "") + str(index.value))
        elif isinstance(index, int):
            name = _name_of(node)
            parts.append(f"[{index}]" + (f" (name {name!r})" if name else ""))
        else:
            parts.append(" (a mapping key)")
    path = "".join(parts)
    if key is None:
        return path or "the top level"
    return f"{path}, key {key!r}" if path else f"key {key!r}"


StrictLoader.add_constructor(INT_TAG, StrictLoader.construct_yaml_int)
StrictLoader.add_constructor(FLOAT_TAG, StrictLoader.construct_yaml_float)


def _name_of(node) -> str | None:
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode) and k.value == "name" and isinstance(v, yaml.ScalarNode):
                return v.value
    return None


def yaml_error_line(e: yaml.YAMLError) -> str:
    """One line for a YAML error: ``line 3, column 7: <problem> (<context>)``."""
    if not isinstance(e, yaml.MarkedYAMLError):
        return "not valid YAML: " + " ".join(str(e).split())
    mark = e.problem_mark or e.context_mark
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    problem = " ".join(str(e.problem or "").split())
    if isinstance(e, StrictYamlError):
        return where + problem
    context = " ".join(str(e.context or "").split())
    if context and e.context_mark is not None and e.context_mark is not mark:
        context += f" at line {e.context_mark.line + 1}"
    return where + "not valid YAML: " + problem + (f" ({context})" if context else "")


def load_yaml_text(text: str, source: str) -> Any:
    """Parse YAML ``text`` with ``StrictLoader``; ``InputError`` naming ``source`` on any problem."""
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 -- StrictLoader is a SafeLoader
    except yaml.YAMLError as e:
        raise InputError(f"{source}: {yaml_error_line(e)}") from None


def read_user_file(path: str | Path, *, what: str, max_bytes: int, expected: str) -> bytes:
    """The bytes of a user's file, at most ``max_bytes`` read (a pipe or a growing file has no size
    to trust). ``InputError`` naming the file and ``what`` it is for a missing, unreadable or
    oversized file, or a directory (``expected``: what should have been there)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise InputError(
                    f"{path}: {what} is {size} bytes; at most {max_bytes} ({max_bytes / 1024:g} KiB) are read"
                )
            data = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: {what} is a directory, expected {expected}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read {what} ({e.strerror or e})") from None
    if len(data) > max_bytes:
        raise InputError(
            f"{path}: {what} is over {max_bytes} bytes ({max_bytes / 1024:g} KiB), the most that is read"
        )
    return data


def load_yaml_file(path: str | Path, *, what: str = "config", max_bytes: int = MAX_FILE_BYTES) -> Any:
    """Read a user's YAML file: at most ``max_bytes``, UTF-8, parsed with ``StrictLoader``.

    ``what`` names the kind of file in messages ("robot description"). Raises ``InputError``
    (one line naming the file) for a missing or unreadable file, one over the size cap,
    bytes that are not UTF-8, and everything ``StrictLoader`` refuses.
    """
    path = Path(path)
    data = read_user_file(path, what=what, max_bytes=max_bytes, expected="a YAML file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise InputError(
            f"{path}: {what} is not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}, "
            f"line {line}); save it as UTF-8"
        ) from None
    return load_yaml_text(text, str(path))
