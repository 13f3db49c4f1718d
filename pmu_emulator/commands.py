"""The load-change command: the payload of a C37.118 extended command frame (CMD 0x0008).

C37.118.2-2011 leaves the content of the extended frame (EXTFRAME, a whole number of 16-bit words after the
CMD word) to the user. The emulator defines one payload, so that a client can change the load of the running
system as the paper's DSE platform does with the RTDS. All fields are big-endian (network order), like the
rest of the frame::

    offset  size  field
    0       4     MAGIC    ASCII "LDCH"
    4       1     VERSION  1
    5       1     OP       1 = set the load to (P, Q); 2 = add (P, Q) to the present load
    6       2     BUS      uint16, the load bus (Anderson & Fouad numbering, e.g. 5)
    8       4     SEQ      uint32, chosen by the client, echoed in the emulator's log
    12      8     P        float64, active power in pu on the 100 MVA system base (consumed by the load)
    20      8     Q        float64, reactive power in pu on the 100 MVA system base
    28            (end: 28 bytes = 14 words)

Example: disconnect the load at bus 5 = ``encode_load_change(LoadChangeRequest(bus=5, p=0.0, q=0.0))``.

A client encodes the payload with :func:`encode_load_change` and sends it with
``CommandFrame(command=Command.EXTENDED, extended=payload)`` (``PdcClient.send_command`` does this).
The emulator decodes it with :func:`decode_load_change`; a payload it cannot decode raises
:class:`CommandPayloadError` with what is wrong and where, and the server counts it and keeps serving.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

MAGIC = b"LDCH"
VERSION = 1
_LAYOUT = struct.Struct(">4sBBHIdd")
PAYLOAD_SIZE = _LAYOUT.size  # 28 bytes
assert PAYLOAD_SIZE % 2 == 0  # EXTFRAME is made of 16-bit words

# The largest |P|, |Q| a command may carry, pu on 100 MVA (100 GW): a guard against garbage, not physics.
MAX_ABS_PU = 1000.0


class LoadOp(enum.IntEnum):
    """What a load-change command does with (P, Q)."""

    SET = 1
    ADD = 2


class CommandPayloadError(ValueError):
    """An extended command payload that is not a valid load-change command (says what and at which offset)."""

    def __init__(self, message: str, offset: int | None = None) -> None:
        self.offset = offset
        where = f" (at payload byte {offset})" if offset is not None else ""
        super().__init__(message + where)


@dataclass(frozen=True)
class LoadChangeRequest:
    """A load change at bus ``bus``: ``p``, ``q`` in pu on the 100 MVA base; ``op`` says set or add."""

    bus: int
    p: float
    q: float
    op: LoadOp = LoadOp.SET
    seq: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.bus, int) and 1 <= self.bus <= 0xFFFF):
            raise CommandPayloadError(f"bus must be an integer in 1..65535, got {self.bus!r}")
        if not (isinstance(self.seq, int) and 0 <= self.seq <= 0xFFFFFFFF):
            raise CommandPayloadError(f"seq must be an integer in 0..4294967295, got {self.seq!r}")
        for name in ("p", "q"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and abs(value) <= MAX_ABS_PU):
                raise CommandPayloadError(f"{name} must be a finite number of pu with |{name}| <= "
                                          f"{MAX_ABS_PU}, got {value!r}")
        object.__setattr__(self, "op", LoadOp(self.op))

    def target(self, present_p: float, present_q: float) -> tuple[float, float]:
        """The load (P, Q) in pu after this command, given the present load."""
        if self.op is LoadOp.ADD:
            return present_p + self.p, present_q + self.q
        return float(self.p), float(self.q)


def encode_load_change(request: LoadChangeRequest) -> bytes:
    """The 28-byte EXTFRAME payload of ``request`` (see the module docstring for the layout)."""
    return _LAYOUT.pack(MAGIC, VERSION, int(request.op), request.bus, request.seq, float(request.p),
                        float(request.q))


def decode_load_change(payload: bytes) -> LoadChangeRequest:
    """Parse an EXTFRAME payload; raises :class:`CommandPayloadError` saying what is wrong and where."""
    payload = bytes(payload)
    if len(payload) < 6:
        raise CommandPayloadError(f"load-change payload too short: {len(payload)} bytes, need {PAYLOAD_SIZE}")
    if payload[:4] != MAGIC:
        raise CommandPayloadError(f"not a load-change payload: magic {payload[:4]!r}, expected {MAGIC!r}", 0)
    if payload[4] != VERSION:
        raise CommandPayloadError(f"unsupported load-change payload version {payload[4]}, this emulator "
                                  f"speaks version {VERSION}", 4)
    if len(payload) != PAYLOAD_SIZE:
        raise CommandPayloadError(f"load-change payload version {VERSION} is {PAYLOAD_SIZE} bytes, "
                                  f"got {len(payload)}")
    _, _, op, bus, seq, p, q = _LAYOUT.unpack(payload)
    if op not in LoadOp._value2member_map_:
        raise CommandPayloadError(f"unknown load-change operation {op} (1 = set, 2 = add)", 5)
    if bus == 0:
        raise CommandPayloadError("load-change bus 0 is not a bus", 6)
    for name, value, offset in (("P", p, 12), ("Q", q, 20)):
        if not math.isfinite(value) or abs(value) > MAX_ABS_PU:
            raise CommandPayloadError(f"load-change {name} = {value!r} pu is not finite or beyond "
                                      f"+-{MAX_ABS_PU} pu", offset)
    return LoadChangeRequest(bus=bus, p=p, q=q, op=LoadOp(op), seq=seq)
