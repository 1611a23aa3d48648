"""A field added to a message in one place only fails here. For each message (``servo_cr``,
``measured``, ``leader/measured``), every field of its dataclass, changed alone to another valid
value, changes what the encoder writes, comes back from the decoder, changes the recording's row
unless ``bridge.recording.UNRECORDED`` says why not, and is a row of the message's table in
docs/protocol.md; the encoder writes no key the dataclass and the table do not have."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest

from bridge.recording import UNRECORDED, leader_cells, row, servo_cells
from common.codec import (
    decode_leader_measured,
    decode_measured,
    decode_servo,
    encode_leader_measured,
    encode_measured,
    encode_servo,
)
from common.errors import InvalidInput
from common.fields import Layout, integer, wire
from common.messages import LAYOUTS, Echo, FollowerMeasured, LeaderMeasured, ServoCr, field_table
from tests.test_codec import LEADER, MEASURED, SERVO
from tests.test_protocol_doc import DOC, table

TEXT = {"mode": "cooperative", "state": "hold", "leader": "omni-2", "fault": "handle stale"}  # other valid strings
ENVELOPE = {"v"}  # the schema version: one value only, checked by tests/test_codec_attacks.py
BASE_MEASURED = dataclasses.replace(
    MEASURED, q_dot_applied=(0.0,) * 5, fault="fbg stale"
)  # (every optional field given)


def other(name: str, value):
    """Another valid value of a field (same type and shape, a small step away)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return 0.3 if math.isnan(value) else value + 1e-3
    if isinstance(value, str):
        return TEXT[name]
    if isinstance(value, dict):
        return {**value, "servo": 1}
    if isinstance(value, tuple) and value and isinstance(value[0], str):
        return (*value, "joint_position")
    if isinstance(value, tuple):
        return tuple(other(name, v) for v in value)
    raise AssertionError(f"no other value for {name}={value!r}: teach this test the field's type")


def variants(message):
    """(name, message with that one field changed), nested fields as ``echo.seq``; optional fields
    also as None."""
    for field in dataclasses.fields(message):
        name, value = field.name, getattr(message, field.name)
        if name in ENVELOPE:
            continue
        if dataclasses.is_dataclass(value):
            for inner in dataclasses.fields(value):
                changed = dataclasses.replace(value, **{inner.name: other(inner.name, getattr(value, inner.name))})
                yield f"{name}.{inner.name}", dataclasses.replace(message, **{name: changed})
        else:
            yield name, dataclasses.replace(message, **{name: other(name, value)})
        if "None" in str(field.type):
            yield f"{name}=None", dataclasses.replace(message, **{name: None})


def same(a, b) -> bool:  # == with NaN equal to itself
    return msgpack.packb(dataclasses.astuple(a)) == msgpack.packb(dataclasses.astuple(b))


MESSAGES = {
    "servo_cr": (SERVO, lambda m: encode_servo(m), lambda p: decode_servo(p)[0],
                 lambda m: servo_cells(m), "sher/<robot>/servo_cr/<leader-id>"),
    "measured": (BASE_MEASURED, encode_measured, decode_measured, lambda m: row(m, None, None),
                 "sher/<robot>/measured"),
    "leader/measured": (LEADER, encode_leader_measured, decode_leader_measured, leader_cells,
                        "sher/<robot>/leader/measured/<leader-id>"),
}  # fmt: skip
CASES = [(kind, name, variant) for kind, spec in MESSAGES.items() for name, variant in variants(spec[0])]


def test_each_message_has_its_fields_tried():  # (a generator gone wrong would try none)
    counts = {kind: sum(k == kind for k, _, _ in CASES) for kind in MESSAGES}
    assert counts["servo_cr"] >= 10 and counts["measured"] >= 30 and counts["leader/measured"] >= 15, counts


@pytest.mark.parametrize("kind, name, variant", CASES, ids=[f"{k}:{n}" for k, n, _ in CASES])
def test_a_field_changed_alone_reaches_the_wire_the_decoder_and_the_recording(kind, name, variant):
    base, encode, decode, cells, _ = MESSAGES[kind]
    assert encode(variant) != encode(base), f"{kind}: the encoder does not write {name}"
    assert same(decode(encode(variant)), variant), f"{kind}: {name} does not come back from the decoder"
    field = name.split("=")[0]
    if field in UNRECORDED[type(base)] or field.split(".")[0] in UNRECORDED[type(base)]:
        assert cells(variant) == cells(base) or name.endswith("=None"), f"{kind}: {name} is recorded after all"
    else:
        assert cells(variant) != cells(base), f"{kind}: {name} is not in the recording (or not in UNRECORDED)"


@pytest.mark.parametrize("kind", MESSAGES)
def test_the_wire_keys_are_the_fields_and_the_protocol_tables_rows(kind):
    base, encode, _, _, key = MESSAGES[kind]
    wire = set(msgpack.unpackb(encode(base)))
    names = {f.name for f in dataclasses.fields(base)} | ENVELOPE
    if kind == "servo_cr":
        names.add("echo")  # (carried beside the sample: encode_servo's echo)
    assert wire == names, f"{kind}: on the wire {sorted(wire - names)}, not on the wire {sorted(names - wire)}"
    documented = set(table(key))
    assert documented == wire, f"{kind}: undocumented {sorted(wire - documented)}, not sent {sorted(documented - wire)}"
    base_wire = msgpack.unpackb(encode(base) if kind != "servo_cr" else encode_servo(base, Echo(1, 2, 3, 4)))
    section = DOC.split(f"### `{key}`", 1)[1].split("\n#", 1)[0]
    for name, value in base_wire.items():  # a map's keys are named in its row
        row_text = next(line for line in section.splitlines() if line.startswith(f"| `{name}` |"))
        for inner in value if isinstance(value, dict) else ():
            assert f"`{inner}`" in row_text, f"{kind}: {name}.{inner} is not in its row of docs/protocol.md"


def test_unrecorded_names_only_fields_there_are():
    for cls, fields in UNRECORDED.items():
        base = next(spec[0] for spec in MESSAGES.values() if type(spec[0]) is cls)
        extra = {"echo"} if cls is ServoCr else set()  # (carried beside the sample)
        assert set(fields) <= {name.split("=")[0] for name, _ in variants(base)} | extra, cls
    assert set(UNRECORDED) == {ServoCr, FollowerMeasured, LeaderMeasured}


@pytest.mark.parametrize("kind", MESSAGES)
def test_the_protocol_tables_are_the_declarations(kind):
    """docs/protocol.md's table of each message is, row for row, what its declaration says (regenerate
    it with ``python -m common.messages``)."""
    key = MESSAGES[kind][4]
    assert LAYOUTS[key].cls is type(MESSAGES[kind][0])
    assert field_table(DOC, key)[2] == LAYOUTS[key].doc_rows(), (
        f"{kind}: docs/protocol.md's table is not its declaration's: run python -m common.messages"
    )


def _declared(**extra):
    """A message with a declared ``seq`` and the ``extra`` fields (int) as given."""
    fields = [("seq", int, wire(integer(), "sequence number", columns=("seq",)))]
    return dataclasses.make_dataclass("Sample", fields + [(k, int, f) for k, f in extra.items()], frozen=True)


def test_a_field_declared_nowhere_or_half_is_refused_at_import():
    assert Layout(_declared(), "sample", 3).columns == ("seq",)
    with pytest.raises(TypeError, match="not declared for the wire"):
        Layout(_declared(extra_count=dataclasses.field(default=0)), "sample", 3)
    with pytest.raises(TypeError, match="neither recording columns nor a reason"):
        Layout(_declared(extra_count=wire(integer(), "a count")), "sample", 3)
    added = Layout(_declared(extra_count=wire(integer(), "a count", columns=("extra_count",))), "sample", 3)
    assert added.columns == ("seq", "extra_count") and "| `extra_count` | int | | yes | a count |" in added.doc_rows()
    sample = added.cls(1, 7)
    assert added.to_wire(sample) == {"v": 3, "seq": 1, "extra_count": 7} and added.cells(sample) == [1, 7]
    assert added.fast({"v": 3, "seq": 1, "extra_count": 7}) == sample
    with pytest.raises(InvalidInput, match="field 'extra_count' is missing"):
        added.from_wire({"v": 3, "seq": 1})
