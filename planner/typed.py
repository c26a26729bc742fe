"""Typed models (msgspec ``Struct``): decoding with one-line errors that name the field.

msgspec does the work (types, required and unknown keys, bounds); this module only turns its
``ValidationError`` into a ``BadInput`` worded as the rest of the product words errors:
``plan.samples.t[3]: expected float, got str``, ``Arm.seq: unknown key (allowed: plan_id,
t_start)``. A ``__post_init__`` check raises ``ValueError("FIELD: text")`` (FIELD relative to
its struct) and the field is joined to the path msgspec reports.
"""

from __future__ import annotations

import re
from typing import Any, TypeVar

import msgspec

from planner.errors import BadInput, one_line

T = TypeVar("T")

_AT = re.compile(r"^(?P<msg>.*?)(?: - at `(?P<key>key` in `)?(?P<path>\$[^`]*)`)?$", re.S)
_TOKEN = re.compile(r"\.([^.\[]+)|\[([^\]]*)\]")
_FIELD_MSG = re.compile(r"^(?P<field>[A-Za-z_][\w.\[\]-]*): (?P<rest>.*)$", re.S)


class TypedInputError(BadInput):
    """A payload that does not fit its typed model; ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}" if field_name else message)
        self.field = field_name
        self._message = message

    def __reduce__(self):  # picklable across the worker pool
        return (type(self), (self.field, self._message))


def convert(obj: Any, type_: type[T], where: str, *, error: type[TypedInputError] = TypedInputError,
            root_only: bool = False) -> T:
    """``obj`` (builtins: dicts, lists, numbers; numpy scalars from in-process callers count as
    numbers) as ``type_``; ``error`` naming the field. ``root_only``: ``where`` names only the
    object and its own keys (``request: expected a table``, ``request.speed: unknown key``), a
    field deeper down is named from its key (``start.lambda1``, not ``request.start.lambda1``)."""
    try:
        return msgspec.convert(msgspec.to_builtins(obj, enc_hook=_builtin), type_)
    except msgspec.ValidationError as exc:
        raise _error(str(exc), type_, where, error, root_only=root_only, value_of=obj) from None
    except (TypeError, NotImplementedError) as exc:  # a value no JSON or TOML table can hold
        raise error(where, one_line(str(exc))) from None
    except RecursionError:
        raise error(where, "nested too deeply") from None


def decode_json(payload: bytes | bytearray | memoryview | str, type_: type[T], where: str, *,
                error: type[TypedInputError] = TypedInputError) -> T:
    """JSON ``payload`` as ``type_``: not JSON (NaN and Infinity are not) or not fitting
    ``type_`` is ``error`` naming the field."""
    return _decode(msgspec.json.decode, "JSON", payload, type_, where, error)


def decode_msgpack(payload: bytes | bytearray | memoryview, type_: type[T], where: str, *,
                   error: type[TypedInputError] = TypedInputError) -> T:
    """MessagePack ``payload`` as ``type_``, with ``decode_json``'s errors."""
    return _decode(msgspec.msgpack.decode, "MessagePack", payload, type_, where, error)


def _decode(decode: Any, fmt: str, payload: Any, type_: type[T], where: str, error: type[TypedInputError]) -> T:
    try:
        return decode(payload, type=type_)
    except msgspec.ValidationError as exc:
        raise _error(str(exc), type_, where, error) from None
    except msgspec.DecodeError as exc:
        raise error(where, f"not valid {fmt}: {exc}") from None
    except RecursionError:
        raise error(where, f"not valid {fmt}: nested too deeply") from None


def _builtin(obj: Any) -> Any:
    """numpy scalars and arrays (what the numerical code hands over) as builtins."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None and type(obj).__module__ == "numpy":
        return tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.json.Encoder(enc_hook=_builtin)  # stateless: its only setting is the hook


def encode_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON of a struct (or builtins); numpy scalars and arrays as numbers and lists."""
    return _ENCODER.encode(obj)


_MSGPACK_ENCODER = msgspec.msgpack.Encoder(enc_hook=_builtin)


def encode_msgpack(obj: Any) -> bytes:
    """MessagePack of a struct (or builtins); bytes as bin, numpy scalars and arrays as numbers and lists."""
    return _MSGPACK_ENCODER.encode(obj)


def json_schema(type_: Any) -> dict[str, Any]:
    """The JSON Schema (2020-12) of a typed model."""
    return msgspec.json.schema(type_)


# ---------------------------------------------------------------------------------------------
# msgspec's message -> ours.


def _error(text: str, root: Any, where: str, error: type[TypedInputError], *, root_only: bool = False,
           value_of: Any = None) -> TypedInputError:
    m = _AT.match(text)
    assert m is not None  # the pattern matches any text
    msg, path, suffix = m["msg"], m["path"] or "$", ""
    tokens = [t[1] if t[1] is not None else t[2] for t in _TOKEN.finditer(path[1:])]
    if (u := re.fullmatch(r"Object contains unknown field `(.*)`", msg, re.S)):
        allowed = _struct_fields(_walk(root, tokens))
        tokens.append(one_line(u[1]))
        msg = f"unknown key (allowed: {', '.join(allowed)})" if allowed else "unknown key"
    elif (r := re.fullmatch(r"Object missing required field `(.*)`", msg, re.S)):
        tokens.append(r[1])
        msg = "required"
    elif (e := re.fullmatch(r"Invalid enum value (.*)", msg, re.S)):
        values = _choices(_walk(root, tokens))
        msg = f"{e[1]} is not one of: {', '.join(values)}" if values else f"invalid value {e[1]}"
    elif (f := _FIELD_MSG.match(msg)) and not m["key"]:
        suffix = f["field"]  # named by a __post_init__ check: kept as written
        msg = f["rest"]
    else:
        msg = re.sub(r"`([^`]*)`", r"\1", msg)
        msg = msg[:1].lower() + msg[1:]
        if msg.startswith("expected") and ", got" not in msg and value_of is not None:
            found, value = _value_at(value_of, tokens)
            if found and isinstance(value, (int, float, str)):
                msg += f", got {one_line(repr(value))[:40]}"  # a bound missed: say by what
    if m["key"]:
        msg = f"a key: {msg}"
    # root_only: a key of the object itself is still named with ``where`` (request.speed)
    field = "" if root_only and (len(tokens) > 1 or suffix) else where
    for t in tokens:
        field += f"[{t}]" if t.isdigit() or t == "..." else (f".{t}" if field else t)
    if suffix:
        field += f".{suffix}" if field else suffix
    return error(one_line(field), one_line(msg))


def _value_at(obj: Any, tokens: list[str]) -> tuple[bool, Any]:
    """The value at ``tokens`` in builtins ``obj`` (dict keys, list indices), if it is there."""
    for tok in tokens:
        if isinstance(obj, dict) and tok in obj:
            obj = obj[tok]
        elif isinstance(obj, (list, tuple)) and tok.isdigit() and int(tok) < len(obj):
            obj = obj[int(tok)]
        else:
            return False, None
    return True, obj


def _walk(root: Any, tokens: list[str]) -> Any:
    """The ``msgspec.inspect`` type at ``tokens`` below ``root`` (None where it cannot tell)."""
    from msgspec import inspect

    node: Any = inspect.type_info(root)
    for tok in tokens:
        node = _unwrap(node)
        if isinstance(node, inspect.UnionType):  # e.g. a path or a table: below it, the table
            structs = [t for t in node.types if isinstance(t, inspect.StructType)]
            node = structs[0] if len(structs) == 1 else node
        if isinstance(node, inspect.StructType):
            node = next((f.type for f in node.fields if f.encode_name == tok), None)
        elif isinstance(node, (inspect.ListType, inspect.VarTupleType, inspect.SetType, inspect.FrozenSetType)):
            node = node.item_type
        elif isinstance(node, inspect.TupleType):
            node = node.item_types[int(tok)] if tok.isdigit() and int(tok) < len(node.item_types) else None
        elif isinstance(node, inspect.DictType):
            node = node.value_type
        else:
            return None
        if node is None:
            return None
    return _unwrap(node)


def _unwrap(node: Any) -> Any:
    from msgspec import inspect

    if isinstance(node, inspect.UnionType):
        inner = [t for t in node.types if not isinstance(t, inspect.NoneType)]
        return inner[0] if len(inner) == 1 else node
    return node


def _struct_fields(node: Any) -> list[str]:
    from msgspec import inspect

    return [f.encode_name for f in node.fields] if isinstance(node, inspect.StructType) else []


def _choices(node: Any) -> list[str]:
    from msgspec import inspect

    if isinstance(node, inspect.EnumType):
        return [str(m.value) for m in node.cls]
    if isinstance(node, inspect.LiteralType):
        return [str(v) for v in node.values]
    if isinstance(node, inspect.UnionType):  # e.g. a table or "current": the strings it allows
        return [c for t in node.types for c in _choices(t)] + [f"a {t.cls.__name__.removesuffix('Table').lower()} table" for t in node.types
                                                              if isinstance(t, inspect.StructType)]
    return []


__all__ = ["TypedInputError", "convert", "decode_json", "decode_msgpack", "encode_json", "encode_msgpack", "json_schema"]
