"""The ZeroMQ+msgpack wire format, shared by the emulator's server and the controller's link.

Each message is one msgpack map with a "type". Cyclic process data travels as the raw PDO image
(transport/pdo.py) in a msgpack bin, tagged with its cycle number. Unpacking is limited in size and
takes no extension types: msgpack only, nothing that could unpickle.

client → server                                   server → client
{"type": "hello"}                                 {"type": "hello", "protocol", "n_drives", "drive_names",
                                                   "period_s", "clock", "lockstep_answer", "identity"}
{"type": "pdo", "cycle": k, "rx": bytes}          {"type": "pdo", "cycle": k, "tx": bytes, "plant_cycle",
                                                   "wkc", ["al"]}
{"type": "sdo_read", "seq", "drive", "index", "sub"}   {"type": "sdo_read", "seq", "ok": true, "value"}
{"type": "sdo_write", ..., "value"}               {"type": "sdo_write", "seq", "ok": true}
                                                  or {"ok": false, "abort": code, "error": text}
{"type": "set_payload", "seq", "mass_kg", "com_m"}  {"type": "set_payload", "seq", "ok"}
{"type": "stats", "seq"}                          {"type": "stats", "seq", ...counters}
anything malformed                                {"type": "error", "error": text} (counted by the server)

"wkc" is the working counter an LRW over the same slaves would return: 3 per slave in OP; a slave
out of OP (SAFE-OP: inputs only) counts 1, and then "al" lists [slave, AL status, AL status code]
for each such slave (AL status 0x14: SAFE-OP + error). A "hello" begins a new session: the server
resets its cycle bookkeeping (cycle numbers may start again from 1), the drives keep their state.
A "pdo" cycle must not be older than the last one (stale) nor more than 60 000 ahead of it (refused,
not adopted). A request may go unanswered: the client's timeout is its lost-frame detection.
"lockstep_answer" says which inputs a lockstep "pdo" reply carries: "after_step", those sampled after
the period its outputs act in; "before_step", those of the period before (the plant steps after the
reply is sent, as an ESC answers; one cycle more between a torque and the inputs that show it).
"""

from __future__ import annotations

import msgpack

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 65536  # a PDO image for 100 drives is 1.5 kB; anything near this is wrong
CLIENT_TYPES = ("hello", "pdo", "sdo_read", "sdo_write", "set_payload", "stats")
LOCKSTEP_ANSWERS = ("after_step", "before_step")


class MessageError(ValueError):
    pass


def pack(message: dict) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def unpack(data: bytes) -> dict:
    """Bytes → message map. Raises MessageError for anything that is not a well-formed map."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    try:
        message = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=4096,
            max_array_len=1024,
            max_map_len=64,
            max_ext_len=0,
        )
    except Exception as error:  # msgpack raises several types (ExtraData, FormatError, ValueError…)
        raise MessageError(f"not a msgpack message: {type(error).__name__}: {error}") from None
    if not isinstance(message, dict):
        raise MessageError(f"message must be a map, got {type(message).__name__}")
    if not isinstance(message.get("type"), str):
        raise MessageError("message has no string 'type'")
    return message


def require_int(message: dict, key: str, low: int, high: int) -> int:
    value = message.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"'{key}' must be an integer, got {value!r}")
    if not low <= value <= high:
        raise MessageError(f"'{key}' = {value} is outside [{low}, {high}]")
    return value


def require_bytes(message: dict, key: str) -> bytes:
    value = message.get(key)
    if not isinstance(value, bytes):
        raise MessageError(f"'{key}' must be bytes, got {type(value).__name__}")
    return value
