"""msgspec errors turned into one-line errors that name the field (planner.typed)."""

from __future__ import annotations

from typing import Annotated

import msgspec
import pytest

from planner.errors import BadInput
from planner.typed import TypedInputError, convert, decode_json


class Inner(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    x: Annotated[int, msgspec.Meta(ge=0)]
    pair: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.x == 13:
            raise ValueError("x: unlucky")


class Outer(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    name: str
    inner: Inner
    table: dict[str, Inner] = {}


@pytest.mark.parametrize("obj, match", [
    ({"name": "a", "inner": {"x": 1}, "zz": 0}, r"^M\.zz: unknown key \(allowed: name, inner, table\)$"),
    ({"name": "a", "inner": {"x": 1, "y": 0}}, r"^M\.inner\.y: unknown key \(allowed: x, pair\)$"),
    ({"name": "a", "inner": {}}, r"^M\.inner\.x: required$"),
    ({"inner": {"x": 1}}, r"^M\.name: required$"),
    ({"name": "a", "inner": {"x": -1}}, r"^M\.inner\.x: expected int >= 0, got -1$"),
    ({"name": "a", "inner": {"x": True}}, r"^M\.inner\.x: expected int, got bool$"),
    ({"name": "a", "inner": {"x": 13}}, r"^M\.inner\.x: unlucky$"),
    ({"name": "a", "inner": {"x": 1, "pair": [1]}}, r"^M\.inner\.pair: expected array of length 2, got 1$"),
    ({"name": "a", "inner": {"x": 1}, "table": {"k": {"x": "1"}}}, r"^M\.table\[\.\.\.\]\.x: expected int, got str$"),
    ({"name": "a", "inner": {"x": 1}, "table": {"k": {"x": 1, "q\x1b[2J": 0}}}, r"^M\.table\[\.\.\.\]\.q\\x1b\[2J: unknown key"),
    ([], r"^M: expected object, got array$"),
])
def test_errors_name_the_field(obj, match):
    with pytest.raises(TypedInputError, match=match) as err:
        convert(obj, Outer, "M")
    assert isinstance(err.value, BadInput) and "\n" not in str(err.value)
    assert str(err.value).startswith(err.value.field + ": ")


def test_decode_json_errors():
    with pytest.raises(TypedInputError, match=r"^M: not valid JSON"):
        decode_json(b"{", Outer, "M")
    with pytest.raises(TypedInputError, match=r"^M: not valid JSON"):
        decode_json(b'{"name": NaN}', Outer, "M")
    with pytest.raises(TypedInputError, match=r"^M\.name: expected str, got int$"):
        decode_json(b'{"name": 1}', Outer, "M")
    assert decode_json(b'{"name": "a", "inner": {"x": 2}}', Outer, "M") == Outer("a", Inner(2))


def test_error_survives_pickling():
    import pickle

    with pytest.raises(TypedInputError) as err:
        convert({}, Outer, "M")
    again = pickle.loads(pickle.dumps(err.value))
    assert (str(again), again.field) == (str(err.value), err.value.field)
