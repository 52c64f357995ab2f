"""The machine-readable interface (spinehil/hil/schema.json): generated from messages.LAYOUTS,
and enough to encode and decode every message without the project's codec."""
import hashlib
import hmac
import json
import struct

import numpy as np
import pytest

from spinehil.hil import messages as m

SCHEMA = json.loads(m.SCHEMA_FILE.read_text())
KEY = b"schema-test-key"
RUN = bytes(range(8))
TYPES = {"u8": "B", "u32": "I", "u64": "Q", "f64": "d"}


def test_the_shipped_schema_is_the_generated_one():
    assert SCHEMA == json.loads(json.dumps(m.schema())), "run `python -m spinehil.hil.messages` to rewrite it"


def _pack_header(fields: dict) -> bytes:
    """The header from the schema's field table alone (offsets and types)."""
    out = bytearray(SCHEMA["header"]["size"])
    for f in SCHEMA["header"]["fields"]:
        if f["name"] in ("magic", "run_id"):
            out[f["offset"]:f["offset"] + len(fields[f["name"]])] = fields[f["name"]]
        elif f["type"] in TYPES:
            struct.pack_into("<" + TYPES[f["type"]], out, f["offset"], fields[f["name"]])
    return bytes(out)


@pytest.mark.parametrize("name", sorted(SCHEMA["messages"]))
def test_every_message_encodes_and_decodes_from_the_schema_alone(name):
    spec = SCHEMA["messages"][name]
    rng = np.random.default_rng(spec["type_id"])
    values = {f["name"]: rng.normal(size=f["count"]) for f in spec["body"]}
    body = b"".join(struct.pack(f"<{f['count']}d", *values[f["name"]]) for f in spec["body"])
    src = SCHEMA["sources"][spec["publishers"][0]]
    head = _pack_header({"magic": b"SH", "version": SCHEMA["version"], "type": spec["type_id"], "source": src,
                         "run_id": RUN, "seq": 7, "flags": SCHEMA["flags"]["safe"], "t_sample": 1.25,
                         "t_send_ns": 123, "body_len": len(body)})
    tag = hmac.new(KEY, head + body, hashlib.sha256).digest()[:SCHEMA["tag"]["size"]]
    payload = head + body + tag
    assert len(payload) == spec["size"] and spec["tag_offset"] == len(head) + len(body)
    msg = m.Codec(KEY, RUN).decode(payload)          # the project's decoder accepts it
    assert msg.kind == name and msg.seq == 7 and msg.source == spec["publishers"][0] and msg.flags == 1
    for f in spec["body"]:
        assert msg[f["name"]] == pytest.approx(values[f["name"]])
    # and the other way: the project's encoding read back at the schema's offsets
    enc = m.Codec(KEY, RUN, spec["publishers"][0]).encode(name, 9, 2.5, values)
    for f in spec["body"]:
        got = struct.unpack_from(f"<{f['count']}d", enc, f["offset"])
        assert got == pytest.approx(values[f["name"]])
    assert enc[-16:] == hmac.new(KEY, enc[:-16], hashlib.sha256).digest()[:16]


def test_publishers_and_keys_are_in_the_schema():
    assert SCHEMA["messages"]["valves"]["publishers"] == ["controller"]
    assert SCHEMA["messages"]["sensors"]["key"] == "spinehil/<rig>/sensors"
    assert set(SCHEMA["sources"]) >= {"supervisor", "rig", "controller", "model", "recorder"}
