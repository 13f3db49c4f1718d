"""Frames encoded by pyc37 (pypmu's codec, a second and independent implementation) decode to the values pyc37
was given, and pyc37 reads back what we encode.

pyc37 takes raw wire values (integer counts, radians x 1e-4, mHz deviation); we return engineering units, so
the expected values below apply the standard's scalings to what pyc37 was given.
"""

from __future__ import annotations

import cmath
import collections.abc  # noqa: F401  pyc37 does `import collections` and then uses collections.abc.Sequence
import math
import struct

import pytest

pyc37_frame = pytest.importorskip("pyc37.frame", reason="pyc37 (pypmu's codec) is a test dependency")
PycCfg2 = pyc37_frame.ConfigFrame2
PycData = pyc37_frame.DataFrame
PycCommand = pyc37_frame.CommandFrame
PycHeader = pyc37_frame.HeaderFrame

from dse_stream.c37118 import (  # noqa: E402
    CommandFrame,
    ConfigFrame,
    DataFrame,
    HeaderFrame,
    Timestamp,
    decode_frame,
    encode_frame,
)

SOC = 1_700_000_000


def f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


# pyc37 STAT tuple: (measurement status, sync, sorting, trigger, cfg_change, modified, time_quality, unlocked,
# trigger_reason)
STAT_OK = ("ok", True, "timestamp", False, False, False, 0, "<10", 0)
# Every STAT field set, as a raw word (pyc37's own STAT packing overflows 16 bits with these fields): data
# error 2, not synced, by arrival, trigger, config change, modified, time quality 5, unlocked 2, reason 9.
STAT_ODD = 0b10_1_1_1_1_1_101_10_1001


def test_integer_rectangular_frame_decodes_to_scaled_values() -> None:
    cfg = PycCfg2(
        7, 1_000_000, 1, "SUB A", 7, 0x0000, 3, 2, 1,
        ["VA", "VB", "IA", "AN1", "AN2"] + [f"B{i}" for i in range(16)],
        [(915527, "v"), (915527, "v"), (45776, "i")], [(1, "pow"), (10, "rms")], [(0x0000, 0xFFFF)],
        60, 22, 30, soc=SOC, frasec=1, version=2,
    )  # fmt: skip
    ours_cfg = decode_frame(cfg.convert2bytes())
    assert isinstance(ours_cfg, ConfigFrame)
    pmu = ours_cfg.pmus[0]
    assert [c.name for c in pmu.phasors] == ["VA", "VB", "IA"] and [c.name for c in pmu.analogs] == [
        "AN1",
        "AN2",
    ]
    assert [c.current for c in pmu.phasors] == [False, False, True]
    assert [c.kind for c in pmu.analogs] == [0, 1] and pmu.cfgcnt == 22 and ours_cfg.data_rate == 30

    ph = [(14635, 0), (-7318, -12676), (1092, 5)]
    # (pyc37 cannot encode negative integer analogs: it packs them unsigned)
    df = PycData(
        7, STAT_ODD, ph, -250, 17, [123, 45], [0x3C12], cfg, soc=SOC, frasec=(16_817, "-", True, False, 6)
    )
    frame = decode_frame(df.convert2bytes(), ours_cfg)
    assert isinstance(frame, DataFrame)
    assert frame.time.soc == SOC and frame.time.fraction == 16_817 and frame.time.quality == 6
    assert frame.time.leap_direction and frame.time.leap_occurred and not frame.time.leap_pending
    (b,) = frame.pmus
    assert b.phasors == pytest.approx([complex(14635, 0) * 9.15527, complex(-7318, -12676) * 9.15527,
                                       complex(1092, 5) * 0.45776])  # fmt: skip
    assert b.freq == pytest.approx(60 - 0.250) and b.rocof == pytest.approx(0.17)
    assert b.analogs == (123.0, 450.0)  # ANUNIT 1 and 10
    assert b.digitals == (0x3C12,)
    st = b.stat
    assert (st.data_error, st.sync_error, st.sorting, st.trigger, st.config_change, st.data_modified) == (
        2, True, True, True, True, True,
    )  # fmt: skip
    assert (st.time_quality, st.unlocked_time, st.trigger_reason) == (5, 2, 9)


def test_float_polar_multi_pmu_frame_decodes_to_the_given_values() -> None:
    cfg = PycCfg2(
        60, 1_000_000, 2, ["PMU1", "PMU2"], [61, 62], [0x000F, 0x000F], [2, 1], [1, 0], [0, 1],
        [["V1", "I1", "A1"], ["V2"] + [f"D{i}" for i in range(16)]], [[(0, "v"), (0, "i")], [(0, "v")]],
        [[(1, "rms")], []], [[], [(0x0001, 0xFFFF)]], [50, 50], [3, 4], 50, soc=SOC, frasec=1, version=2,
    )  # fmt: skip
    ours_cfg = decode_frame(cfg.convert2bytes())
    assert [p.idcode for p in ours_cfg.pmus] == [61, 62] and [p.fnom for p in ours_cfg.pmus] == [50.0, 50.0]
    ph = [[(101.5, 0.25), (12.0, -2.5)], [(99.0, 3.0)]]
    # pyc37 reads a float FREQ as a deviation and range-checks it to +-32.767, though the standard sends the
    # absolute frequency: the value goes on the wire as given, and we read the wire value.
    df = PycData(60, [STAT_OK, STAT_OK], ph, [0.0125, -0.5], [0.5, -1.25], [[42.5], []], [[], [0x0F0F]], cfg,
                 soc=SOC, frasec=500_000)  # fmt: skip
    frame = decode_frame(df.convert2bytes(), ours_cfg)
    b1, b2 = frame.pmus
    assert b1.phasors == pytest.approx([cmath.rect(101.5, 0.25), cmath.rect(12.0, -2.5)], rel=1e-6)
    assert b2.phasors == pytest.approx([cmath.rect(99.0, 3.0)], rel=1e-6)
    assert (b1.freq, b1.rocof, b2.freq, b2.rocof) == (f32(0.0125), 0.5, -0.5, -1.25)
    assert b1.analogs == (42.5,) and b2.digitals == (0x0F0F,)


def test_integer_polar_frame_decodes_angles_in_radians() -> None:
    cfg = PycCfg2(1, 1_000_000, 1, "P", 1, 0x0001, 1, 0, 0, ["V"], [(100_000, "v")], [], [], 60, 0, 60,
                  soc=SOC, frasec=1, version=2)  # fmt: skip
    ours_cfg = decode_frame(cfg.convert2bytes())
    df = PycData(1, STAT_OK, [(12_000, -20_944)], 0, 0, [], [], cfg, soc=SOC, frasec=1)
    (z,) = decode_frame(df.convert2bytes(), ours_cfg).pmus[0].phasors
    assert abs(z) == pytest.approx(12_000 * 1.0) and cmath.phase(z) == pytest.approx(-2.0944)


def test_command_and_header_frames_from_pyc37() -> None:
    for cmd, code in (("start", 2), ("stop", 1), ("header", 3), ("cfg1", 4), ("cfg2", 5), ("cfg3", 6)):
        frame = decode_frame(PycCommand(9, cmd, soc=SOC, frasec=250_000).convert2bytes())
        assert isinstance(frame, CommandFrame) and frame.command == code and frame.idcode == 9
    ext = decode_frame(PycCommand(9, "extended", b"\x01\x02\x03\x04", soc=SOC, frasec=1).convert2bytes())
    assert ext.command == 8 and ext.extended == b"\x01\x02\x03\x04"
    hdr = decode_frame(PycHeader(9, "Hello from pyc37", soc=SOC, frasec=1).convert2bytes())
    assert isinstance(hdr, HeaderFrame) and hdr.text == "Hello from pyc37"


def test_pyc37_reads_back_what_we_encode() -> None:
    cfg = PycCfg2(
        7, 1_000_000, 1, "SUB A", 7, 0x0000, 2, 1, 1, ["VA", "IA", "AN1"] + [f"B{i}" for i in range(16)],
        [(915527, "v"), (45776, "i")], [(1, "pow")], [(0x0000, 0xFFFF)], 60, 1, 30,
        soc=SOC, frasec=1, version=2,
    )  # fmt: skip
    ours_cfg = decode_frame(cfg.convert2bytes())
    assert encode_frame(ours_cfg) == cfg.convert2bytes()
    df = PycData(7, STAT_OK, [(100, -200), (-3, 4)], 1234, -56, [789], [0x0001], cfg, soc=SOC, frasec=33_333)
    ours = decode_frame(df.convert2bytes(), ours_cfg)
    data = encode_frame(ours, ours_cfg)
    assert data == df.convert2bytes()
    back = PycData.convert2frame(data, cfg)
    # (pyc37's get_phasors() turns single-PMU phasors to polar whatever it is asked; read its raw words
    # instead)
    assert [PycData._int2phasor(p, cfg._data_format) for p in back._phasors] == [(100, -200), (-3, 4)]
    assert (back.get_freq(), back.get_dfreq(), back.get_analog(), back.get_digital()) == (
        1234,
        -56,
        [789],
        [1],
    )


def test_24_bit_fraction_survives_where_pyc37_masks_it_to_23_bits() -> None:
    # SEL devices use TIME_BASE 16,777,215; any frame in the second half of a second has FRACSEC bit 23 set.
    cfg = PycCfg2(1, 16_777_215, 1, "SEL", 1, 0x000E, 1, 0, 0, ["V"], [(0, "v")], [], [], 60, 0, 60,
                  soc=SOC, frasec=1, version=2)  # fmt: skip
    ours_cfg = decode_frame(cfg.convert2bytes())
    fraction = 12_582_911  # 0.75 s
    df = PycData(1, STAT_OK, [(1.0, 0.0)], 0.0, 0.0, [], [], cfg, soc=SOC, frasec=fraction)
    ours = decode_frame(df.convert2bytes(), ours_cfg)
    assert ours.time.fraction == fraction
    assert ours.time.seconds == pytest.approx(SOC + 0.75, abs=1e-7)
    theirs = PycData.convert2frame(df.convert2bytes(), cfg).get_measurements()["time"]
    assert math.isclose(theirs, SOC + 0.25, abs_tol=1e-6)  # pyc37: half a second early


def test_timestamp_from_seconds_round_trips_through_pyc37_time() -> None:
    t = Timestamp.from_seconds(SOC + 0.123456, 1_000_000)
    assert (t.soc, t.fraction) == (SOC, 123_456)
    t = Timestamp.from_seconds(SOC + 0.9999999, 1_000_000)
    assert (t.soc, t.fraction) == (SOC + 1, 0)  # rounds to the next second and carries
