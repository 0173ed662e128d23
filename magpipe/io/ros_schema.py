"""Message types from the schema an MCAP file carries: ``ros2msg``, ``ros2idl`` or ``ros1msg``.

No ROS installation is needed: ``ros2msg`` and ``ros1msg`` (``.msg`` texts joined by ``===``
lines with ``MSG: pkg/Name``) are parsed by the parser mcap-ros2-support vendors; ``ros2idl``
(``.idl`` texts joined by ``IDL: pkg/msg/Name`` headers) by the small OMG IDL subset parser
below (modules, structs, typedefs, sequences, arrays, bounded strings; constants and
annotations are skipped).  Both give one form: :class:`Schema`, a type name -> its fields.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..errors import FormatError

__all__ = ["Schema", "Field", "parse_schema", "PRIMITIVE_SIZES"]

PRIMITIVE_SIZES = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}  # fmt: skip
STRING = "string"


@dataclass(frozen=True)
class Field:
    """One field: ``base`` a primitive, ``"string"`` or a type name; ``array`` None (one
    value), an int (a fixed array of that length) or -1 (a sequence, length in the message)."""

    name: str
    base: str
    array: int | None = None


@dataclass
class Schema:
    """The types of one schema: ``types[name]`` is the list of fields of type ``name``."""

    root: str
    types: dict

    def fields(self, name):
        """The fields of type ``name``, found by full name, ``pkg/Name`` or ``Name`` alone."""
        if name in self.types:
            return self.types[name]
        parts = name.split("/")
        for key in (f"{parts[0]}/{parts[-1]}", parts[-1]):
            if key in self.types:
                return self.types[key]
        raise KeyError(name)


_TIME = {
    "ros2": [Field("sec", "int32"), Field("nanosec", "uint32")],
    "ros1": [Field("secs", "uint32"), Field("nsecs", "uint32")],
    "ros1d": [Field("secs", "int32"), Field("nsecs", "int32")],
}


def parse_schema(name, encoding, data):
    """The :class:`Schema` of a schema record; FormatError naming it when it does not parse."""
    try:
        text = data.decode() if isinstance(data, bytes | bytearray | memoryview) else str(data)
        if encoding == "ros2idl":
            types = _parse_idl(text)
        else:
            types = _parse_msg(name, text, ros1=encoding == "ros1msg")
    except FormatError:
        raise
    except Exception as exc:  # the vendored parser raises many kinds
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FormatError(f"schema {name} ({encoding}) does not parse: {msg[:100]}") from None
    schema = Schema(name, types)
    try:
        _check_resolves(schema, name, set())
    except KeyError as exc:
        raise FormatError(f"schema {name} ({encoding}) uses type {exc.args[0]}, not defined in it") from None
    return schema


def _check_resolves(schema, name, seen):
    if name in seen:
        return
    seen.add(name)
    for f in schema.fields(name):
        if f.base not in PRIMITIVE_SIZES and f.base != STRING:
            _check_resolves(schema, f.base, seen)


# -- .msg ------------------------------------------------------------------------------------


def _parse_msg(name, text, ros1):
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    time = _TIME["ros1" if ros1 else "ros2"]
    types = {
        "builtin_interfaces/Time": time,
        "builtin_interfaces/Duration": _TIME["ros1d"] if ros1 else time,
    }
    text = "\n".join(s for s in text.splitlines() if s.strip())
    current = name
    for part in re.split(r"^={3,}\s*$", text, flags=re.MULTILINE):
        m = re.search(r"^MSG:\s+(\S+)\s*$", part, flags=re.MULTILINE)
        if m:
            current = m.group(1)
            part = part[: m.start()] + part[m.end() :]
        if ros1:  # ROS 1's builtin time types and the bare Header
            part = re.sub(r"^(\s*)time(\W)", r"\1builtin_interfaces/Time\2", part, flags=re.MULTILINE)
            part = re.sub(r"^(\s*)duration(\W)", r"\1builtin_interfaces/Duration\2", part, flags=re.M)
            part = re.sub(r"^(\s*)Header(\s)", r"\1std_msgs/Header\2", part, flags=re.MULTILINE)
        pkg, msg = current.split("/")[0], current.split("/")[-1]
        spec = parse_message_string(pkg, msg, part)
        fields = []
        for f in spec.fields:
            t = f.type
            base = t.type if t.is_primitive_type() else f"{t.pkg_name}/{t.type}"
            if base == "wstring":
                raise FormatError(f"schema {name}: wstring fields are not supported ({f.name})")
            array = None
            if t.is_array:
                array = t.array_size if t.array_size and not t.is_upper_bound else -1
            fields.append(Field(f.name, base, array))
        types[f"{pkg}/{msg}"] = fields
        types.setdefault(msg, fields)
    return types


# -- .idl ------------------------------------------------------------------------------------

_IDL_PRIMITIVES = {
    "boolean": "bool", "octet": "byte", "char": "char", "int8": "int8", "uint8": "uint8",
    "int16": "int16", "uint16": "uint16", "int32": "int32", "uint32": "uint32", "int64": "int64",
    "uint64": "uint64", "short": "int16", "unsigned short": "uint16", "long": "int32",
    "unsigned long": "uint32", "long long": "int64", "unsigned long long": "uint64",
    "float": "float32", "double": "float64", "string": STRING,
}  # fmt: skip
_TOKEN = re.compile(r'\s*(::|[A-Za-z_]\w*|\d+|"(?:[^"\\]|\\.)*"|\S)')


def _strip_idl(text):
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.DOTALL)
    text = re.sub(r"//[^\n]*", " ", text)
    text = re.sub(r"^\s*#[^\n]*", " ", text, flags=re.MULTILINE)
    out, i = [], 0
    while i < len(text):  # annotations: @name, @name(...) with strings inside
        if text[i] == "@":
            m = re.compile(r"@\s*[A-Za-z_][\w:]*\s*").match(text, i)
            i = m.end() if m else i + 1
            if i < len(text) and text[i] == "(":
                depth, i = 1, i + 1
                while i < len(text) and depth:
                    c = text[i]
                    if c == '"':
                        j = re.compile(r'"(?:[^"\\]|\\.)*"').match(text, i)
                        i = j.end() if j else i + 1
                        continue
                    depth += (c == "(") - (c == ")")
                    i += 1
            continue
        out.append(text[i])
        i += 1
    return "".join(out)


def _parse_idl(text):
    parts = re.split(r"^={3,}\s*$", text, flags=re.MULTILINE)
    tokens = []
    for part in parts:
        part = re.sub(r"^IDL:\s+\S+\s*$", " ", part, flags=re.MULTILINE)
        tokens += [m.group(1) for m in _TOKEN.finditer(_strip_idl(part))]
    types, typedefs = {}, {}
    _IdlParser(tokens, types, typedefs).definitions([])
    types.setdefault("builtin_interfaces/msg/Time", _TIME["ros2"])
    types.setdefault("builtin_interfaces/msg/Duration", _TIME["ros2"])
    return types


class _IdlParser:
    def __init__(self, tokens, types, typedefs):
        self.t, self.i, self.types, self.typedefs = tokens, 0, types, typedefs

    def peek(self):
        return self.t[self.i] if self.i < len(self.t) else ""

    def take(self, want=None):
        tok = self.peek()
        if want is not None and tok != want:
            raise FormatError(f"IDL: expected {want!r}, got {tok or 'the end'!r}")
        self.i += 1
        return tok

    def definitions(self, scope):
        while self.peek() and self.peek() != "}":
            kw = self.take()
            if kw == "module":
                name = self.take()
                self.take("{")
                self.definitions([*scope, name])
                self.take("}")
            elif kw == "struct":
                name = self.take()
                if self.peek() == ";":  # a forward declaration
                    pass
                else:
                    self.take("{")
                    self.types["/".join([*scope, name])] = self.members(scope)
                    self.take("}")
            elif kw == "typedef":
                base, array = self.type_spec(scope)
                name = self.take()
                dims = self.dims()
                self.typedefs["/".join([*scope, name])] = self.typedefs[name] = (base, dims or array)
            else:  # const, enum, union...: skipped to their ';' (braces balanced)
                depth = 1 if self.t[self.i - 1] == "{" else 0
                while self.peek() and (depth or self.peek() != ";"):
                    depth += (self.peek() == "{") - (self.peek() == "}")
                    self.i += 1
            if self.peek() == ";":
                self.take()

    def dims(self):
        n = None
        while self.peek() == "[":
            self.take()
            size = int(self.take())
            self.take("]")
            n = size if n is None else n * size
        return n

    def type_spec(self, scope):
        tok = self.take()
        if tok == "sequence":
            self.take("<")
            base, _ = self.type_spec(scope)
            if self.peek() == ",":
                self.take()
                self.take()
            self.take(">")
            return base, -1
        if tok in ("string", "wstring"):
            if tok == "wstring":
                raise FormatError("IDL: wstring fields are not supported")
            if self.peek() == "<":
                self.take()
                self.take()
                self.take(">")
            return STRING, None
        if tok == "unsigned" or (tok == "long" and self.peek() in ("long", "double")):
            while self.peek() in ("short", "long"):
                tok += " " + self.take()
        name = tok
        while self.peek() == "::":
            self.take()
            name += "/" + self.take()
        if name in _IDL_PRIMITIVES:
            return _IDL_PRIMITIVES[name], None
        for key in (name, "/".join([*scope, name])):
            if key in self.typedefs:
                return self.typedefs[key]
        return name, None

    def members(self, scope):
        fields = []
        while self.peek() != "}":
            base, array = self.type_spec(scope)
            while True:
                name = self.take()
                dims = self.dims()
                fields.append(Field(name, base, dims if dims is not None else array))
                if self.peek() != ",":
                    break
                self.take()
            self.take(";")
        return fields
