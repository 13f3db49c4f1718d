"""Property-based checks of the codec (hypothesis).

- Random valid configurations (CFG-1/2/3, both SYNC versions, every FORMAT combination, several PMU blocks)
  round-trip byte-exactly and compare equal after decoding.
- Random data frames, packed here by a small independent packer straight from raw wire values, decode to the
  engineering values the standard defines and re-encode to the same bytes.
- Truncated, bit-flipped and random bytes never raise anything outside the C37118Error family.
"""

from __future__ import annotations

import cmath
import math
import struct
from binascii import crc_hqx

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from dse_stream.c37118 import (
    AnalogChannel,
    C37118Error,
    CommandFrame,
    ConfigFrame,
    DataFrame,
    DigitalWord,
    Format,
    HeaderFrame,
    PhasorChannel,
    PmuConfig,
    Stat,
    StreamDecoder,
    Timestamp,
    decode_frame,
    encode_cfg3_fragments,
    encode_frame,
)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-32768, 32767)
f32 = st.floats(width=32)  # any float32, NaN and infinities included
f32_finite = st.floats(width=32, allow_nan=False, allow_infinity=False)


def f32_range(lo: float, hi: float) -> st.SearchStrategy[float]:
    """float32 values in [lo, hi]; the bounds must be float32 numbers (dyadic fractions here)."""
    return st.floats(lo, hi, width=32)


ascii16 = st.text(
    st.sampled_from("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-./ "), max_size=16
).map(lambda s: s.rstrip(" "))  # CFG-1/2 names are space-padded: trailing spaces cannot survive, by design
utf8_name = st.text(max_size=12)
timestamps = st.builds(
    Timestamp,
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**24 - 1),
    st.just(1_000_000),
    st.integers(0, 15),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)


@st.composite
def pmu_configs(draw, kind: int, idcode: int) -> PmuConfig:
    fmt = draw(st.builds(Format, st.booleans(), st.booleans(), st.booleans(), st.booleans()))
    name = ascii16 if kind < 3 else utf8_name
    phasors = []
    for _ in range(draw(st.integers(0, 4))):
        if kind < 3:
            ch = PhasorChannel(draw(name), draw(st.booleans()), draw(st.integers(1, 0xFFFFFF)) / 100_000)
        else:
            # A rotation of float rectangular phasors cannot be undone exactly in float32; CFG-3 devices send
            # float phasors already scaled (Y = 1, theta = 0, the standard says), so it is only drawn for the
            # others.
            rotatable = not fmt.phasor_float or fmt.polar
            theta = draw(f32_range(-0.5, 0.5)) if rotatable else 0.0
            ch = PhasorChannel(
                draw(name), draw(st.booleans()), draw(f32_range(2**-10, 2**10)), theta, draw(u16),
                draw(st.integers(0, 7)),
                draw(st.integers(0, 255)),
            )  # fmt: skip
        phasors.append(ch)
    analogs = []
    for _ in range(draw(st.integers(0, 3))):
        if kind < 3:
            scale = draw(st.integers(-(2**23), 2**23 - 1).filter(bool))
            analogs.append(AnalogChannel(draw(name), draw(st.integers(0, 255)), float(scale)))
        else:
            offset = 0.0 if fmt.analog_float else draw(f32_range(-100, 100))
            analogs.append(AnalogChannel(draw(name), 0, draw(f32_range(2**-10, 2**10)), offset))
    digitals = [
        DigitalWord(tuple(draw(st.lists(name, min_size=16, max_size=16))), draw(u16), draw(u16))
        for _ in range(draw(st.integers(0, 2)))
    ]
    extras = {}
    if kind == 3:
        loc = st.one_of(f32_finite, st.just(math.inf))
        extras = dict(
            g_pmu_id=draw(st.binary(min_size=16, max_size=16)), lat=draw(loc), lon=draw(loc), elev=draw(loc),
            svc_class=draw(st.sampled_from("MP")), window=draw(st.integers(-(2**31), 2**31 - 1)),
            grp_dly=draw(st.integers(-(2**31), 2**31 - 1)),
        )  # fmt: skip
    return PmuConfig(
        draw(name), idcode, fmt, tuple(phasors), tuple(analogs), tuple(digitals),
        draw(st.sampled_from([50.0, 60.0])),
        draw(u16), **extras,
    )  # fmt: skip


@st.composite
def configs(draw, kinds=(1, 2, 3)) -> ConfigFrame:
    kind = draw(st.sampled_from(kinds))
    n = draw(st.integers(1, 3))
    ids = draw(st.lists(st.integers(0, 0xFFFF), min_size=n, max_size=n, unique=True))
    time_base = (
        draw(st.sampled_from([1_000_000, 16_777_215, 1]))
        if draw(st.booleans())
        else draw(st.integers(1, 2**24 - 1))
    )
    return ConfigFrame(
        kind,
        draw(st.integers(0, 0xFFFF)),
        draw(timestamps).with_time_base(
            time_base
        ),  # a configuration's own time stamp counts in its TIME_BASE
        time_base,
        draw(st.integers(-32768, 32767)),
        tuple(draw(pmu_configs(kind, i)) for i in ids),
        draw(st.sampled_from([1, 2])),
    )


# ---------------------------------------------------------------------------------- an independent raw packer


@st.composite
def raw_block(draw, p: PmuConfig, kind: int) -> list[tuple[str, float | int]]:
    """One PMU block as (struct code, raw wire value) pairs, in wire order."""
    f = p.format
    out: list[tuple[str, float | int]] = [("H", draw(u16))]
    for c in p.phasors:
        rotated = kind == 3 and c.angle_offset != 0.0
        if f.phasor_float and not f.polar:
            out += [("f", draw(f32)), ("f", draw(f32))]
        elif f.phasor_float:  # polar float: magnitude > 0, angle inside (-pi, pi) after the offset
            mag = draw(f32_range(2**-10, 2**20))
            ang = (
                draw(f32_range(2**-10, 2.5)) * draw(st.sampled_from([1, -1]))
                if rotated
                else draw(f32_range(-3.140625, 3.140625))
            )
            out += [("f", mag), ("f", ang)]
        elif not f.polar:
            if draw(st.integers(0, 9)) == 0:
                out += [("h", -32768), ("h", -32768)]  # a missing phasor
            else:
                out += [("h", draw(st.integers(-32767, 32767))), ("h", draw(st.integers(-32767, 32767)))]
        else:
            if draw(st.integers(0, 9)) == 0:
                out += [("H", 0x8000), ("h", -32768)]
            else:
                lim = 25_000 if rotated else 31_415
                out += [("H", draw(st.integers(1, 0xFFFF))), ("h", draw(st.integers(-lim, lim)))]
    out += [("f", draw(f32)), ("f", draw(f32))] if f.freq_float else [("h", draw(i16)), ("h", draw(i16))]
    for _ in p.analogs:
        out.append(("f", draw(f32)) if f.analog_float else ("h", draw(i16)))
    out += [("H", draw(u16)) for _ in p.digitals]
    return out


def pack_raw(cfg: ConfigFrame, time: Timestamp, version: int, blocks: list) -> bytes:
    fields = [v for b in blocks for v in b]
    layout = ">BBHHII" + "".join(c for c, _ in fields)
    size = struct.calcsize(layout) + 2
    body = struct.pack(
        layout, 0xAA, version, size, cfg.idcode, time.soc, time.fracsec, *(v for _, v in fields)
    )
    return body + struct.pack(">H", crc_hqx(body, 0xFFFF))


@st.composite
def raw_data_frames(draw) -> tuple[ConfigFrame, bytes, list, Timestamp]:
    cfg = draw(configs())
    time = draw(timestamps)
    blocks = [draw(raw_block(p, cfg.kind)) for p in cfg.pmus]
    return cfg, pack_raw(cfg, time, draw(st.sampled_from([1, 2])), blocks), blocks, time


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-9)


def same_c(a: complex, b: complex) -> bool:
    return same(a.real, b.real) and same(a.imag, b.imag)


def expected_values(p: PmuConfig, kind: int, raw: list) -> tuple:
    """Engineering values from raw values, by the standard's definitions (independent of the codec's code)."""
    vals = [v for _, v in raw]
    f = p.format
    i = 1
    phasors = []
    for c in p.phasors:
        a, b = vals[i], vals[i + 1]
        i += 2
        y = c.scale
        th = c.angle_offset if kind == 3 else 0.0
        if f.phasor_float and kind < 3:
            y = 1.0  # PHUNIT is ignored for float phasors
        # the 0x8000 filler: in the angle of an integer polar phasor, in either part of a rectangular one
        if not f.phasor_float and (b == -32768 if f.polar else -32768 in (a, b)):
            phasors.append(complex(math.nan, math.nan))
        elif f.polar:
            ang = b if f.phasor_float else b * 1e-4
            phasors.append(cmath.rect(a * y, ang + th))
        else:
            phasors.append(complex(a, b) * cmath.rect(y, th) if th else complex(a * y, b * y))
    fr, rocof = vals[i], vals[i + 1]
    i += 2
    if not f.freq_float:
        fr = math.nan if fr == -32768 else p.fnom + fr / 1000
        rocof = math.nan if rocof == -32768 else rocof / 100
    analogs = []
    for c in p.analogs:
        v = vals[i]
        i += 1
        if not f.analog_float and v == -32768:
            analogs.append(math.nan)
        elif kind == 3:
            analogs.append(v * c.scale + c.offset)
        else:
            analogs.append(v if f.analog_float else v * c.scale)
    return vals[0], phasors, fr, rocof, analogs, vals[i:]


# ------------------------------------------------------------------------------------------------- properties


@SETTINGS
@given(configs())
def test_configuration_frames_round_trip_byte_exact(cfg: ConfigFrame) -> None:
    data = encode_frame(cfg)
    back = decode_frame(data)
    assert back == cfg
    assert encode_frame(back) == data


@SETTINGS
@given(configs(kinds=(3,)), st.integers(40, 400))
def test_cfg3_fragments_reassemble_to_the_same_configuration(cfg: ConfigFrame, max_size: int) -> None:
    frames = encode_cfg3_fragments(cfg, max_size)
    assert all(len(f) <= max_size for f in frames)
    dec = StreamDecoder()
    out = dec.feed(b"".join(frames))
    assert out == [cfg]
    assert dec.configs[cfg.idcode] == cfg and not dec.errors


@SETTINGS
@given(raw_data_frames())
def test_data_frames_decode_to_engineering_units_and_reencode_byte_exact(case) -> None:
    cfg, data, blocks, time = case
    frame = decode_frame(data, cfg)
    assert isinstance(frame, DataFrame)
    assert (frame.time.soc, frame.time.fraction, frame.time.quality) == (
        time.soc,
        time.fraction,
        time.quality,
    )
    assert (frame.time.leap_direction, frame.time.leap_occurred, frame.time.leap_pending) == (
        time.leap_direction, time.leap_occurred, time.leap_pending,
    )  # fmt: skip
    for p, raw, got in zip(cfg.pmus, blocks, frame.pmus, strict=True):
        stat, phasors, fr, rocof, analogs, digitals = expected_values(p, cfg.kind, raw)
        assert got.stat == stat
        assert all(same_c(g, e) for g, e in zip(got.phasors, phasors, strict=True)), (got.phasors, phasors)
        assert same(got.freq, fr) and same(got.rocof, rocof)
        assert all(same(g, e) for g, e in zip(got.analogs, analogs, strict=True)), (got.analogs, analogs)
        assert got.digitals == tuple(digitals)
    assert encode_frame(frame, cfg) == data


@SETTINGS
@given(st.integers(0, 0xFFFF), timestamps, st.text(max_size=40), st.sampled_from([1, 2]))
def test_header_frames_round_trip(idcode: int, time: Timestamp, text: str, version: int) -> None:
    frame = HeaderFrame(idcode, time, text, version)
    data = encode_frame(frame)
    assert decode_frame(data) == frame


@SETTINGS
@given(
    st.integers(0, 0xFFFF),
    timestamps,
    st.integers(0, 0xFFFF),
    st.binary(max_size=64),
    st.sampled_from([1, 2]),
)
def test_command_frames_round_trip(idcode: int, time: Timestamp, cmd: int, ext: bytes, version: int) -> None:
    frame = CommandFrame(idcode, time, cmd, ext if cmd == 8 else b"", version)
    data = encode_frame(frame)
    assert decode_frame(data) == frame


# ------------------------------------------------------------------------------------------------- bad input


def _decode_or_codec_error(data: bytes, cfg: ConfigFrame | None) -> None:
    try:
        decode_frame(data, cfg)
    except C37118Error as e:
        assert e.kind and str(e)


@SETTINGS
@given(raw_data_frames(), st.data())
def test_truncated_frames_raise_only_codec_errors(case, data) -> None:
    cfg, frame, _, _ = case
    cut = data.draw(st.integers(0, len(frame) - 1))
    with pytest.raises(C37118Error):
        decode_frame(frame[:cut], cfg)
    _decode_or_codec_error(encode_frame(cfg)[:cut], None)


@SETTINGS
@given(raw_data_frames(), st.data())
def test_bit_flips_raise_only_codec_errors(case, data) -> None:
    cfg, frame, _, _ = case
    for blob in (frame, encode_frame(cfg)):
        bad = bytearray(blob)
        for _ in range(data.draw(st.integers(1, 4))):
            pos = data.draw(st.integers(0, len(bad) - 1))
            bad[pos] ^= 1 << data.draw(st.integers(0, 7))
        assume(bytes(bad) != blob)
        _decode_or_codec_error(bytes(bad), cfg)


@SETTINGS
@given(st.binary(max_size=300), st.sampled_from([0x01, 0x02, 0x11, 0x21, 0x31, 0x41, 0x52, 0x61]))
def test_junk_with_valid_header_and_crc_raises_only_codec_errors(junk: bytes, b1: int) -> None:
    # Junk behind a plausible header and a correct CRC reaches the field parsers, not just the CRC check.
    body = bytes([0xAA, b1]) + struct.pack(">H", len(junk) + 16) + junk[:10].ljust(10, b"\0") + junk[10:]
    body = body[:2] + struct.pack(">H", len(body) + 2) + body[4:]
    frame = body + struct.pack(">H", crc_hqx(body, 0xFFFF))
    _decode_or_codec_error(frame, None)
    dec = StreamDecoder()
    dec.feed(frame + junk)
    dec.finish()


STAT_FIELDS = st.fixed_dictionaries(
    {
        "data_error": st.integers(0, 3),
        "sync_error": st.booleans(),
        "sorting": st.booleans(),
        "trigger": st.booleans(),
        "config_change": st.booleans(),
        "data_modified": st.booleans(),
        "time_quality": st.integers(0, 7),
        "unlocked_time": st.integers(0, 3),
        "trigger_reason": st.integers(0, 15),
    }
)


@SETTINGS
@given(STAT_FIELDS)
def test_stat_fields_built_by_keyword_read_back(fields: dict) -> None:
    stat = Stat(**fields)
    assert {name: getattr(stat, name) for name in fields} == fields
    assert Stat(int(stat)) == stat and 0 <= stat <= 0xFFFF
    assert stat.synced is not fields["sync_error"]


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.floats(0, 1, exclude_max=True), st.integers(1, 2**24 - 1))
def test_timestamp_from_seconds_rounds_to_the_nearest_count(soc: int, frac: float, time_base: int) -> None:
    t = Timestamp.from_seconds(soc + frac, time_base)
    assert 0 <= t.fraction < time_base
    assert abs(t.seconds - (soc + frac)) <= 0.5 / time_base + 1e-6  # float rounding of soc + frac
