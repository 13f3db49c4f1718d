"""Byte-stream side of the codec (sans-IO): cut a TCP byte stream (or a raw capture file) into frames.

``FrameReader`` finds, validates and returns whole frames as bytes; ``StreamDecoder`` decodes them, keeping
the latest configuration of every stream so that data frames can be decoded, and reassembling CFG-3 fragments.
Neither does any I/O: feed them bytes from wherever they come.
"""

from __future__ import annotations

from binascii import crc_hqx
from collections import Counter

from .codec import decode_frame
from .config import CONT_LAST, reassemble_cfg3
from .data import DataFrameCodec
from .errors import (
    BadSync,
    BadVersion,
    C37118Error,
    CrcMismatch,
    FragmentError,
    FrameSizeOutOfRange,
    InvalidField,
    MissingConfig,
    Truncated,
    UnknownFrameType,
    UnknownIdcode,
)
from .frames import (
    DEFAULT_TIME_BASE,
    MAX_FRAME_SIZE,
    MIN_FRAME_SIZE,
    SYNC_BYTE,
    Cfg3Fragment,
    CommandFrame,
    ConfigFrame,
    Frame,
    FrameType,
    HeaderFrame,
)

MAX_PENDING_FRAGMENTS = 1024
"""A CFG-3 in more fragments than this (~64 MiB) is dropped as a FragmentError."""


class FrameReader:
    """Cut a byte stream into validated frames.

    ``feed(chunk)`` returns, in stream order, each whole frame (``bytes``, SYNC/FRAMESIZE/CHK checked) and
    each error (a ``C37118Error`` with ``.offset`` = absolute byte offset in the stream).

    Guarantees:

    - never raises on bad bytes; after an error it skips to the next 0xAA byte that starts a valid frame;
      every loss of sync is reported once, as one error at the offset where it happened (the bytes skipped
      while resynchronising are part of that error), and counted in ``errors`` by kind;
    - the output does not depend on how the bytes are chunked: a decision is taken only when the bytes it
      needs have all arrived, so feeding byte by byte or all at once gives the same frames and errors;
    - memory is bounded by one maximum frame (``max_frame_size`` <= 65,535) plus the chunk being fed; nothing
      is allocated from a length read off the wire beyond that bound;
    - time is linear in the bytes fed (crafted input aside): every byte is scanned for SYNC once, a whole
      frame is copied once, and
      a CRC is computed only over a candidate whose header is plausible (0xAA, a valid type/version byte, a
      FRAMESIZE in range). A candidate that fails its CRC is rescanned from its second byte so that a good
      frame hidden behind a truncated one is not lost; that rescan costs at most ``max_frame_size`` bytes per
      false candidate, which only crafted input produces in bulk (lower ``max_frame_size`` to bound it
      further).
    """

    def __init__(self, max_frame_size: int = MAX_FRAME_SIZE) -> None:
        if not MIN_FRAME_SIZE <= max_frame_size <= MAX_FRAME_SIZE:
            raise ValueError(
                f"max_frame_size must be in {MIN_FRAME_SIZE}..{MAX_FRAME_SIZE}, got {max_frame_size}"
            )
        self.max_frame_size = max_frame_size
        self.errors: Counter[str] = Counter()
        self.frames = 0
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._lost = False  # True from an error until the next good frame

    @property
    def offset(self) -> int:
        """Stream offset of the first byte not yet consumed."""
        return self._base

    @property
    def pending(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[bytes | C37118Error]:
        """Add bytes; return the frames and errors they complete, in stream order."""
        return [item for _, item in self.feed_with_offsets(chunk)]

    def feed_with_offsets(
        self, chunk: bytes | bytearray | memoryview
    ) -> list[tuple[int, bytes | C37118Error]]:
        """As ``feed``, with the stream offset of each frame or error."""
        self._buf += chunk
        return self._scan(eof=False)

    def finish(self) -> list[tuple[int, bytes | C37118Error]]:
        """End of stream: what is left becomes frames (found behind a false start that can never complete) and
        errors (a frame cut short is ``Truncated``), with their offsets. The reader can then take a new
        stream."""
        out = self._scan(eof=True)
        self._lost = False
        return out

    def _scan(self, eof: bool) -> list[tuple[int, bytes | C37118Error]]:
        buf = self._buf
        out: list[tuple[int, bytes | C37118Error]] = []
        n = len(buf)
        pos = 0
        limit = self.max_frame_size
        while pos < n:
            if buf[pos] != SYNC_BYTE:
                if not self._lost:
                    self._error(
                        out,
                        pos,
                        BadSync(
                            f"byte 0x{buf[pos]:02X} where a frame should start (SYNC 0xAA); "
                            "skipping to the next"
                        ),
                    )
                j = buf.find(SYNC_BYTE, pos + 1)
                pos = n if j < 0 else j
                continue
            err: C37118Error
            if n - pos < 4:
                if not eof:
                    break
                err = Truncated(f"stream ended {n - pos} byte(s) into a frame header")
            else:
                b1 = buf[pos + 1]
                size = (buf[pos + 2] << 8) | buf[pos + 3]
                if b1 & 0x80:
                    err = BadSync(f"SYNC second byte 0x{b1:02X} has the reserved bit 7 set")
                elif (b1 & 0x0F) not in (1, 2):
                    err = BadVersion(
                        f"SYNC version {b1 & 0x0F} (byte 0x{b1:02X}); only 1 (2005) and 2 (2011) exist"
                    )
                elif (b1 >> 4) > 5:
                    err = UnknownFrameType(f"SYNC frame type {b1 >> 4} (byte 0x{b1:02X}) is not defined")
                elif not MIN_FRAME_SIZE <= size <= limit:
                    err = FrameSizeOutOfRange(f"FRAMESIZE {size} outside {MIN_FRAME_SIZE}..{limit}")
                elif n - pos < size:
                    if not eof:
                        break
                    err = Truncated(f"stream ended inside a frame: {n - pos} of its {size} bytes")
                else:
                    end = pos + size
                    frame = bytes(buf[pos:end])
                    if not crc_hqx(frame, 0xFFFF):  # the CRC of a frame followed by its right CHK is 0
                        out.append((self._base + pos, frame))
                        self.frames += 1
                        self._lost = False
                        pos = end
                        continue
                    chk = (frame[-2] << 8) | frame[-1]
                    err = CrcMismatch(
                        f"CHK 0x{chk:04X} != CRC-CCITT 0x{crc_hqx(frame[:-2], 0xFFFF):04X} of a {size}-byte "
                        f"frame (type {(b1 >> 4) & 7}): corrupt, or truncated and followed by other bytes"
                    )
            if not self._lost:
                self._error(out, pos, err)
            pos += 1  # resync: look for the next 0xAA after this false start
        del buf[:pos]
        self._base += pos
        return out

    def _error(self, out: list, pos: int, err: C37118Error) -> None:
        err.offset = self._base + pos
        self.errors[err.kind] += 1
        self._lost = True
        out.append((err.offset, err))


class StreamDecoder:
    """Decode a C37.118 byte stream into frames, tracking each stream's configuration.

    ``feed(chunk)`` returns decoded frames and ``C37118Error`` objects (never raises on bad input). The latest
    CFG-2 or CFG-3 of each stream IDCODE (a CFG-1 only until one of those arrives) is kept in ``configs`` and
    decodes that stream's data frames; CFG-3 fragments are reassembled and returned as one ``ConfigFrame``
    (fragments alone are not returned). Header and command frames need no configuration (their time stamps use
    the stream's TIME_BASE when known). ``errors`` counts errors by kind (stream and decode errors alike);
    ``frames_decoded`` counts frames returned.
    """

    def __init__(self, max_frame_size: int = MAX_FRAME_SIZE, time_base: int = DEFAULT_TIME_BASE) -> None:
        self.reader = FrameReader(max_frame_size)
        self.errors = self.reader.errors
        self.configs: dict[int, ConfigFrame] = {}
        self.frames_decoded = 0
        self.default_time_base = time_base
        self._codecs: dict[int, DataFrameCodec] = {}
        self._fragments: dict[int, list[Cfg3Fragment]] = {}

    def add_config(self, config: ConfigFrame) -> None:
        """Use this configuration for the stream's data frames (e.g. one learnt over TCP for a UDP stream)."""
        if config.kind == 1 and self.configs.get(config.idcode, config).kind != 1:
            return  # CFG-1 says what the PMU can send; keep the CFG-2/3 that says what it does send
        self.configs[config.idcode] = config
        self._codecs.pop(config.idcode, None)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Frame | C37118Error]:
        """Add bytes from the stream; return the frames and errors they complete, in stream order."""
        return [item for _, item in self.feed_with_offsets(chunk)]

    def feed_with_offsets(
        self, chunk: bytes | bytearray | memoryview
    ) -> list[tuple[int, Frame | C37118Error]]:
        """As ``feed``, with the stream offset of each frame or error."""
        out: list[tuple[int, Frame | C37118Error]] = []
        for off, item in self.reader.feed_with_offsets(chunk):
            if isinstance(item, C37118Error):
                out.append((off, item))
                continue
            res = self._decode(item, off, True)
            if res is not None:
                out.append((off, res))
        return out

    def finish(self) -> list[C37118Error]:
        """End of stream: a frame cut short, or CFG-3 fragments never completed, come back as errors.

        (Frames found at the very end behind a false start are dropped here; ``finish_with_offsets`` returns
        them too.)"""
        return [item for _, item in self.finish_with_offsets() if isinstance(item, C37118Error)]

    def finish_with_offsets(self) -> list[tuple[int, Frame | C37118Error]]:
        """End of stream: everything the reader still holds, decoded, and the errors, with stream offsets."""
        out: list[tuple[int, Frame | C37118Error]] = []
        for off, item in self.reader.finish():
            res = item if isinstance(item, C37118Error) else self.decode(item, off)
            if res is not None:
                out.append((off, res))
        for idcode, frags in self._fragments.items():
            err = FragmentError(
                f"stream ended with {len(frags)} CFG-3 fragments of IDCODE {idcode} unfinished",
                offset=self.reader.offset,
            )
            self.errors[err.kind] += 1
            out.append((self.reader.offset, err))
        self._fragments.clear()
        return out

    def decode(
        self, frame: bytes | bytearray | memoryview, offset: int | None = None
    ) -> Frame | C37118Error | None:
        """Decode one whole frame (e.g. a UDP datagram) with the tracked configurations.

        Returns the frame, a ``C37118Error`` (counted in ``errors``, ``.offset`` set to ``offset``), or None
        for a CFG-3 fragment that does not complete a configuration yet.
        """
        return self._decode(frame, offset, False)

    def _decode(
        self, frame: bytes | bytearray | memoryview, offset: int | None, validated: bool
    ) -> Frame | C37118Error | None:
        try:
            if len(frame) >= 6 and frame[0] == SYNC_BYTE and not frame[1] & 0xF0:  # data frame: the hot path
                idcode = (frame[4] << 8) | frame[5]
                codec = self._codecs.get(idcode)
                if codec is None:
                    config = self.configs.get(idcode)
                    if config is None:
                        if self.configs:
                            raise UnknownIdcode(
                                f"data frame with IDCODE {idcode}: no configuration of that stream (known: "
                                f"{', '.join(str(i) for i in sorted(self.configs))})"
                            )
                        raise MissingConfig(f"data frame with IDCODE {idcode} before any configuration frame")
                    codec = self._codecs[idcode] = DataFrameCodec.for_config(config)
                result: Frame | None = codec.decode_validated(frame) if validated else codec.decode(frame)
            else:
                result = self._decode_other(frame)
        except C37118Error as err:
            err.offset = offset
            self.errors[err.kind] += 1
            return err
        if result is not None:
            self.frames_decoded += 1
        return result

    def _decode_other(self, data: bytes | bytearray | memoryview) -> Frame | None:
        idcode = (data[4] << 8) | data[5] if len(data) >= 6 else 0
        config = self.configs.get(idcode)
        frame = decode_frame(data, None, config.time_base if config else self.default_time_base)
        if isinstance(frame, ConfigFrame):
            self._fragments.pop(frame.idcode, None)
            self.add_config(frame)
            return frame
        if isinstance(frame, Cfg3Fragment):
            return self._fragment(frame)
        if isinstance(frame, HeaderFrame | CommandFrame):
            return frame
        raise InvalidField(f"unexpected frame type {type(frame).__name__}")  # pragma: no cover

    def _fragment(self, frag: Cfg3Fragment) -> ConfigFrame | None:
        frags = self._fragments.get(frag.idcode)
        if frag.cont_idx == 1:
            if frags:
                self._fragments[frag.idcode] = [frag]
                raise FragmentError(
                    f"CFG-3 (IDCODE {frag.idcode}): a new first fragment (CONT_IDX 1) after {len(frags)} "
                    "fragments of an unfinished one; the old one is dropped"
                )
            self._fragments[frag.idcode] = [frag]
            return None
        if not frags:
            raise FragmentError(
                f"CFG-3 fragment CONT_IDX {frag.cont_idx} (IDCODE {frag.idcode}) without a first one"
            )
        frags.append(frag)
        if frag.cont_idx != CONT_LAST:
            if frag.cont_idx != len(frags) or len(frags) > MAX_PENDING_FRAGMENTS:
                del self._fragments[frag.idcode]
                raise FragmentError(
                    f"CFG-3 fragment CONT_IDX {frag.cont_idx} (IDCODE {frag.idcode}) where "
                    f"{len(frags)} was expected"
                )
            return None
        del self._fragments[frag.idcode]
        cfg = reassemble_cfg3(frags)
        self.add_config(cfg)
        return cfg


def frame_type_of(frame: bytes | bytearray | memoryview) -> FrameType:
    """Frame type from a validated frame's SYNC byte."""
    return FrameType((frame[1] >> 4) & 7)


__all__ = ["FrameReader", "StreamDecoder", "frame_type_of"]
