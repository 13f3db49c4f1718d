"""Whole-frame encode/decode: the common header, CRC, and dispatch by frame type (sans-IO: bytes in, frames
out)."""

from __future__ import annotations

import struct
from binascii import crc_hqx

from . import config as _config
from .data import DataFrameCodec
from .errors import (
    BadSync,
    BadVersion,
    C37118Error,
    CrcMismatch,
    FrameSizeOutOfRange,
    InvalidField,
    MissingConfig,
    Truncated,
    UnknownFrameType,
)
from .frames import (
    DEFAULT_TIME_BASE,
    HEADER_SIZE,
    MAX_FRAME_SIZE,
    MIN_FRAME_SIZE,
    SYNC_BYTE,
    VERSIONS,
    Cfg3Fragment,
    Command,
    CommandFrame,
    ConfigFrame,
    DataFrame,
    Frame,
    FrameType,
    HeaderFrame,
    Timestamp,
)

_HEADER = struct.Struct(">BBHHII")
_COMMANDS = frozenset(c.value for c in Command)
_U16 = struct.Struct(">H")


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-CCITT (polynomial 0x1021, initial value 0xFFFF), as the standard's CHK field."""
    return crc_hqx(data, 0xFFFF)


def peek_header(data: bytes | bytearray | memoryview) -> tuple[FrameType, int, int, int]:
    """Read the first 6 bytes: ``(frame_type, version, framesize, idcode)``; checks SYNC, version and type
    only."""
    if len(data) < 6:
        raise Truncated(f"frame header needs 6 bytes, got {len(data)}")
    b0, b1, size, idcode = data[0], data[1], (data[2] << 8) | data[3], (data[4] << 8) | data[5]
    return _check_sync(b0, b1), b1 & 0x0F, size, idcode


def _check_sync(b0: int, b1: int) -> FrameType:
    if b0 != SYNC_BYTE:
        raise BadSync(f"byte 0 is 0x{b0:02X}, SYNC must start with 0xAA")
    if b1 & 0x80:
        raise BadSync(f"byte 1 is 0x{b1:02X}: SYNC bit 7 is reserved and must be 0")
    version = b1 & 0x0F
    if version not in VERSIONS:
        raise BadVersion(f"SYNC version {version} in byte 1 (0x{b1:02X}); only 1 (2005) and 2 (2011) exist")
    ftype = (b1 >> 4) & 0x07
    if ftype > 5:
        raise UnknownFrameType(f"SYNC frame type {ftype} in byte 1 (0x{b1:02X}) is not defined")
    return FrameType(ftype)


def check_frame(data: bytes | bytearray | memoryview) -> tuple[FrameType, int, int]:
    """Validate SYNC, FRAMESIZE against len(data) and the CRC; return ``(frame_type, version, idcode)``."""
    n = len(data)
    if n < MIN_FRAME_SIZE:
        raise Truncated(f"a frame has at least {MIN_FRAME_SIZE} bytes, got {n}")
    ftype, version, size, idcode = peek_header(data)
    if size < MIN_FRAME_SIZE:
        raise FrameSizeOutOfRange(f"FRAMESIZE {size} (bytes 2-3) is below the minimum {MIN_FRAME_SIZE}")
    if size != n:
        if size > n:
            raise Truncated(f"FRAMESIZE (bytes 2-3) says {size} bytes, only {n} given")
        raise FrameSizeOutOfRange(f"FRAMESIZE (bytes 2-3) says {size} bytes but {n} were given")
    chk = (data[n - 2] << 8) | data[n - 1]
    calc = crc_hqx(data[: n - 2], 0xFFFF)
    if chk != calc:
        raise CrcMismatch(
            f"CHK 0x{chk:04X} (last 2 bytes) != CRC-CCITT 0x{calc:04X} of a {n}-byte {ftype.name} frame"
        )
    return ftype, version, idcode


def pack_header(ftype: int, version: int, size: int, idcode: int, time: Timestamp) -> bytes:
    """The 14-byte common header."""
    if version not in VERSIONS:
        raise InvalidField(f"version {version}: only 1 (2005) and 2 (2011) exist")
    if not MIN_FRAME_SIZE <= size <= MAX_FRAME_SIZE:
        raise FrameSizeOutOfRange(
            f"frame of {size} bytes does not fit FRAMESIZE ({MIN_FRAME_SIZE}..{MAX_FRAME_SIZE})"
        )
    try:
        return _HEADER.pack(SYNC_BYTE, (ftype << 4) | version, size, idcode, time.soc, time.fracsec)
    except struct.error as e:
        raise InvalidField(f"header field out of range (IDCODE {idcode!r}, SOC {time.soc!r}): {e}") from None


def finish(frame_wo_crc: bytes | bytearray) -> bytes:
    """Append CHK."""
    return bytes(frame_wo_crc) + _U16.pack(crc_hqx(frame_wo_crc, 0xFFFF))


def unpack_time(data: bytes | bytearray | memoryview, time_base: int) -> Timestamp:
    soc, fracsec = struct.unpack_from(">II", data, 6)
    return Timestamp.from_fracsec(soc, fracsec, time_base)


def encode_frame(frame: Frame, config: ConfigFrame | None = None) -> bytes:
    """Encode any frame to bytes (with CHK). Data frames need their ConfigFrame (or use DataFrameCodec)."""
    if isinstance(frame, DataFrame):
        if config is None:
            raise MissingConfig(f"encoding a data frame (IDCODE {frame.idcode}) needs its configuration")
        return DataFrameCodec.for_config(config).encode(frame)
    if isinstance(frame, ConfigFrame):
        return _config.encode_config(frame)
    if isinstance(frame, HeaderFrame):
        text = frame.text.encode("utf-8", "surrogateescape")
        size = HEADER_SIZE + len(text) + 2
        return finish(pack_header(FrameType.HEADER, frame.version, size, frame.idcode, frame.time) + text)
    if isinstance(frame, CommandFrame):
        if frame.extended and frame.command != 8:
            raise InvalidField(
                f"CMD 0x{frame.command:04X} carries {len(frame.extended)} extended bytes; only 0x0008 may"
            )
        if not 0 <= frame.command <= 0xFFFF:
            raise InvalidField(f"CMD {frame.command} does not fit in 16 bits")
        size = HEADER_SIZE + 2 + len(frame.extended) + 2
        head = pack_header(FrameType.COMMAND, frame.version, size, frame.idcode, frame.time)
        return finish(head + _U16.pack(frame.command) + bytes(frame.extended))
    if isinstance(frame, Cfg3Fragment):
        return _config.encode_fragment(frame)
    raise TypeError(f"not a C37.118 frame: {type(frame).__name__}")


def decode_frame(
    data: bytes | bytearray | memoryview,
    config: ConfigFrame | None = None,
    time_base: int | None = None,
) -> Frame:
    """Decode one whole frame (CHK checked).

    config: the ConfigFrame that data frames need (its TIME_BASE also applies to header and command frames).
    time_base: TIME_BASE for the time stamps of header and command frames when no config is given (default
    1e6). Configuration frames carry their own TIME_BASE. A fragment of a CFG-3 (CONT_IDX != 0) comes back as
    a ``Cfg3Fragment``. Raises a ``C37118Error`` subclass on any bad input.
    """
    try:
        ftype, version, idcode = check_frame(data)
        if ftype is FrameType.DATA:
            if config is None:
                raise MissingConfig(f"data frame with IDCODE {idcode}: no configuration given to decode it")
            return DataFrameCodec.for_config(config).decode(data)
        if ftype is FrameType.CFG1 or ftype is FrameType.CFG2:
            return _config.decode_cfg12(data, ftype - 1, version, idcode)
        if ftype is FrameType.CFG3:
            return _config.decode_cfg3_frame(data, version, idcode)
        tb = config.time_base if config is not None else (time_base or DEFAULT_TIME_BASE)
        time = unpack_time(data, tb)
        if ftype is FrameType.HEADER:
            text = bytes(data[HEADER_SIZE:-2]).decode("utf-8", "surrogateescape")
            return HeaderFrame(idcode, time, text, version)
        # COMMAND
        if len(data) < HEADER_SIZE + 4:
            raise Truncated(f"command frame of {len(data)} bytes has no CMD word (needs 18)")
        (cmd,) = _U16.unpack_from(data, HEADER_SIZE)
        if cmd in _COMMANDS:
            cmd = Command(cmd)
        return CommandFrame(idcode, time, cmd, bytes(data[HEADER_SIZE + 2 : -2]), version)
    except C37118Error:
        raise
    except (
        struct.error,
        IndexError,
        ValueError,
        UnicodeError,
    ) as e:  # defensive: never leak a non-codec error
        raise InvalidField(f"undecodable frame: {e}") from None


__all__ = ["check_frame", "crc16", "decode_frame", "encode_frame", "peek_header"]
