"""The IEEE C37.118.2-2011 Annex D example frames decode to the values of the standard's tables (D.1 data, D.2
CFG-2, D.3 command, plus the header frame) and re-encode to the same bytes."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from dse_stream.c37118 import (
    Command,
    CommandFrame,
    ConfigFrame,
    CrcMismatch,
    DataFrame,
    FrameType,
    HeaderFrame,
    Stat,
    decode_frame,
    encode_frame,
    peek_header,
)


@pytest.fixture(scope="module")
def annex_d(captures_dir: Path) -> dict[str, bytes]:
    frames = {}
    for line in (captures_dir / "annexD_frames_hex.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, hexstr = line.split()
            frames[name] = bytes.fromhex(hexstr)
    return frames


@pytest.fixture(scope="module")
def cfg2(annex_d: dict[str, bytes]) -> ConfigFrame:
    cfg = decode_frame(annex_d["CFG2"])
    assert isinstance(cfg, ConfigFrame)
    return cfg


def test_cfg2_fields_match_table_d2(cfg2: ConfigFrame) -> None:
    assert (cfg2.kind, cfg2.version, cfg2.idcode) == (2, 1, 7734)
    # SOC 0x448527F0 = 2006-06-06 07:00:00 UTC; FRACSEC 0x56071098: time-quality byte 0x56, fraction 463,000.
    assert cfg2.time.soc == 1_149_577_200
    assert cfg2.time.fraction == 463_000
    assert cfg2.time.quality == 6
    assert cfg2.time.leap_direction is True  # bit 6 set
    assert cfg2.time.leap_occurred is False
    assert cfg2.time.leap_pending is True  # bit 4 set
    assert cfg2.time_base == 1_000_000
    assert cfg2.data_rate == 30 and cfg2.rate_hz == 30.0
    (pmu,) = cfg2.pmus
    assert pmu.station == "Station A" and pmu.idcode == 7734
    f = pmu.format
    assert (f.phasor_float, f.polar, f.freq_float, f.analog_float) == (
        False,
        False,
        False,
        True,
    )  # FORMAT 0x0004
    assert [c.name for c in pmu.phasors] == ["VA", "VB", "VC", "I1"]
    assert [c.current for c in pmu.phasors] == [False, False, False, True]
    assert [c.scale for c in pmu.phasors] == [
        9.15527,
        9.15527,
        9.15527,
        0.45776,
    ]  # PHUNIT 915527, 45776 x 1e-5
    assert [(c.name, c.kind, c.scale) for c in pmu.analogs] == [
        ("ANALOG1", 0, 1.0),  # single point-on-wave
        ("ANALOG2", 1, 1.0),  # RMS
        ("ANALOG3", 2, 1.0),  # peak
    ]
    (dig,) = pmu.digitals
    assert dig.names[0] == "BREAKER 1 STATUS" and dig.names[15] == "BREAKER G STATUS"
    assert (dig.normal, dig.valid) == (0x0000, 0xFFFF)
    assert pmu.fnom == 60.0 and pmu.cfgcnt == 22


def test_data_frame_values_match_table_d1(annex_d: dict[str, bytes], cfg2: ConfigFrame) -> None:
    frame = decode_frame(annex_d["DATA"], cfg2)
    assert isinstance(frame, DataFrame)
    assert frame.idcode == 7734 and frame.version == 1
    # SOC 0x44853600 = 2006-06-06 08:00:00 UTC. The standard's prose says 16,667 us (one frame at 60 Hz) but
    # its hex and its CRC encode 0x41B1 = 16,817: the bytes are authoritative.
    assert frame.time.soc == 1_149_580_800
    assert frame.time.fraction == 16_817
    assert frame.time.seconds == pytest.approx(1_149_580_800.016817, abs=1e-7)
    (b,) = frame.pmus
    assert b.stat == Stat(0) and b.stat.data_error == 0 and not b.stat.sync_error
    # Integer phasors (raw 14635, 0 / -7318, -12676 / -7318, 12675 / 1092, 0) times PHUNIT.
    va, vb, vc, i1 = b.phasors
    assert va == pytest.approx(complex(14635 * 9.15527, 0))
    assert vb == pytest.approx(complex(-7318 * 9.15527, -12676 * 9.15527))
    assert vc == pytest.approx(complex(-7318 * 9.15527, 12675 * 9.15527))
    assert i1 == pytest.approx(complex(1092 * 0.45776, 0))
    assert abs(va) == pytest.approx(133_987.4, rel=1e-6)  # ~134 kV phase-to-neutral
    assert math.degrees(math.atan2(vb.imag, vb.real)) == pytest.approx(-120.0, abs=0.01)
    assert abs(i1) == pytest.approx(499.87, rel=1e-4)
    # FREQ 2500 mHz deviation from 60 Hz, DFREQ 0.
    assert b.freq == pytest.approx(62.5) and b.rocof == 0.0
    assert b.analogs == (100.0, 1000.0, 10000.0)
    assert b.digitals == (0x3C12,)


def test_command_frame_turns_data_on(annex_d: dict[str, bytes]) -> None:
    frame = decode_frame(annex_d["CMD"])
    assert isinstance(frame, CommandFrame)
    assert frame.command == Command.DATA_ON and frame.extended == b""
    assert frame.idcode == 7734 and frame.time.soc == 1_149_591_600
    assert frame.time.fraction == 770_000 and frame.time.quality == 0xF  # clock failure code


def test_header_frame_text(annex_d: dict[str, bytes]) -> None:
    frame = decode_frame(annex_d["HDR"])
    assert isinstance(frame, HeaderFrame)
    assert frame.text == "Hello I'm Header Frame."


@pytest.mark.parametrize("name", ["CFG2", "CMD", "HDR", "CFG2_2PMU"])
def test_non_data_frames_reencode_byte_exact(annex_d: dict[str, bytes], name: str) -> None:
    assert encode_frame(decode_frame(annex_d[name])) == annex_d[name]


@pytest.mark.parametrize(("data", "cfg"), [("DATA", "CFG2"), ("DATA_2PMU", "CFG2_2PMU")])
def test_data_frames_reencode_byte_exact(annex_d: dict[str, bytes], data: str, cfg: str) -> None:
    config = decode_frame(annex_d[cfg])
    assert encode_frame(decode_frame(annex_d[data], config), config) == annex_d[data]


def test_two_pmu_variant_decodes_both_blocks(annex_d: dict[str, bytes]) -> None:
    config = decode_frame(annex_d["CFG2_2PMU"])
    frame = decode_frame(annex_d["DATA_2PMU"], config)
    assert len(config.pmus) == 2 and len(frame.pmus) == 2
    assert frame.pmus[0].phasors == frame.pmus[1].phasors
    assert frame.pmus[1].digitals == (0x3C12,)


def test_peek_header_reads_type_version_size_idcode(annex_d: dict[str, bytes]) -> None:
    assert peek_header(annex_d["DATA"]) == (FrameType.DATA, 1, 52, 7734)
    assert peek_header(annex_d["CFG2"]) == (FrameType.CFG2, 1, len(annex_d["CFG2"]), 7734)


def test_a_flipped_bit_is_a_crc_mismatch(annex_d: dict[str, bytes], cfg2: ConfigFrame) -> None:
    bad = bytearray(annex_d["DATA"])
    bad[20] ^= 0x01
    with pytest.raises(CrcMismatch, match="CRC"):
        decode_frame(bytes(bad), cfg2)
