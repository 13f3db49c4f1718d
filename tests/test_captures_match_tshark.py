"""Every frame in the real device captures decodes to the values Wireshark's tshark shows for it.

Expected values: tests/fixtures/tshark/*.json.gz, tshark's decode of each capture (made by
tests/fixtures/tshark/make_fixtures.sh, which also records the exact command). Our side: capture.py
(TCP reassembly, UDP datagrams, any port) + StreamDecoder, through the same path `dse-stream decode`
uses. Frames are matched per flow, in order, and must end in the same packet tshark shows them in.

Tolerances come from tshark's printing, not from our decoder: phasors, FREQ, ROCOF and analogs are
printed with 3 decimals (so |ours - tshark| <= 0.0005 plus 1e-6 for the rounding of ties), the
fraction of second in milliseconds (computed by tshark in single precision: compared to 1e-3 ms; the raw
FRACSEC integer must match exactly).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from dse_stream.c37118 import CommandFrame, ConfigFrame, DataFrame
from dse_stream.c37118.capture import CaptureDecoder, CaptureReader

FIXTURES = Path(__file__).parent / "fixtures" / "tshark"
CAPTURES = [
    "C37.118_1PMU_TCP.pcap",
    "C37.118_1PMU_UDP.pcap",
    "C37.118_1PMU_UDP_minimal_otherport.pcap",
    "C37.118_4in1PMU_TCP.pcap",
]
PRINT_TOL = 0.0005 + 1e-6  # tshark prints 3 decimals
MS_TOL = 1e-3  # tshark computes the milliseconds in single precision
_TYPES = {1: "cfg1", 2: "cfg2", 3: "cfg3"}


def _fixture(name: str) -> dict:
    with gzip.open(FIXTURES / (Path(name).stem + ".json.gz"), "rt") as fh:
        return json.load(fh)


def _capture(captures_dir: Path, name: str, fixture: dict) -> Path:
    path = captures_dir / name
    if not path.exists():
        pytest.skip(f"{name} is not in {captures_dir}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == fixture["sha256"], (
        f"{path} is not the capture the tshark fixture was made from; "
        "rerun tests/fixtures/tshark/make_fixtures.sh"
    )
    return path


def _decode(path: Path) -> list[dict]:
    """Our frames as (packet, flow, frame, config, chunk, offset) records, in capture order."""
    out = []
    for chunk, offset, item, config in CaptureDecoder(CaptureReader(path)):
        out.append(
            {
                "n": chunk.packet,
                "flow": str(chunk.flow),
                "item": item,
                "config": config,
                "chunk": chunk,
                "offset": offset,
            }
        )
    return out


def _by_flow(records: list[dict]) -> dict[str, list[dict]]:
    flows: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        flows[r["flow"]].append(r)
    return dict(flows)


def _close(ours: float, theirs: float | None, tol: float = PRINT_TOL) -> bool:
    if theirs is None:
        return math.isnan(ours)
    return abs(ours - theirs) <= tol


def _check_time(frame, t: dict, where: str) -> None:
    ts = frame.time
    assert ts.soc == t["soc"], where
    assert ts.fraction == t["fracsec"] & 0xFFFFFF, where
    lsdir, lsocc, lspend, tq = t["tq"]
    # tshark's *label* for bit 6 is the wrong way round (see SOURCES.md), its bit value is right
    assert (int(ts.leap_direction), int(ts.leap_occurred), int(ts.leap_pending), ts.quality) == (
        lsdir,
        lsocc,
        lspend,
        tq,
    ), where


def _check_data(frame: DataFrame, config: ConfigFrame, t: dict, where: str) -> None:
    assert frame.idcode == t["idcode"], where
    assert frame.version == t["version"], where
    _check_time(frame, t, where)
    assert frame.time.fraction / frame.time.time_base * 1000 == pytest.approx(t["frac_ms"], abs=MS_TOL), where
    assert len(frame.pmus) == len(t["pmus"]), where
    for k, (ours, theirs) in enumerate(zip(frame.pmus, t["pmus"], strict=True)):
        at = f"{where} block {k + 1} ({theirs['station']})"
        assert config.pmus[k].station == theirs["station"], at
        assert int(ours.stat) == theirs["stat"], at
        sf = theirs["stat_fields"]
        assert ours.stat.data_error == sf["data_error"], at
        assert int(ours.stat.sync_error) == sf["sync"], at
        assert int(ours.stat.sorting) == sf["sorting"], at
        assert int(ours.stat.trigger) == sf["trigger"], at
        assert int(ours.stat.config_change) == sf["cfg_change"], at
        assert int(ours.stat.data_modified) == sf["data_modified"], at
        assert ours.stat.time_quality == sf["pmu_tq"], at
        assert ours.stat.unlocked_time == sf["t_unlock"], at
        assert ours.stat.trigger_reason == sf["trigger_reason"], at
        assert len(ours.phasors) == len(theirs["phasors"]), at
        for j, (z, (re, im)) in enumerate(zip(ours.phasors, theirs["phasors"], strict=True)):
            assert _close(z.real, re) and _close(z.imag, im), f"{at} phasor {j + 1}: {z} vs {re}+j{im}"
        assert _close(ours.freq, theirs["freq"]), f"{at} FREQ {ours.freq} vs {theirs['freq']}"
        assert _close(ours.rocof, theirs["rocof"]), f"{at} ROCOF {ours.rocof} vs {theirs['rocof']}"
        assert len(ours.analogs) == len(theirs["analogs"]), at
        for j, (a, b) in enumerate(zip(ours.analogs, theirs["analogs"], strict=True)):
            assert _close(a, b), f"{at} analog {j + 1}: {a} vs {b}"
        assert list(ours.digitals) == theirs["digitals"], at


def _check_config(cfg: ConfigFrame, t: dict, where: str) -> None:
    assert _TYPES[cfg.kind] == t["type"] and cfg.idcode == t["idcode"], where
    _check_time(cfg, t, where)
    assert cfg.time_base == t["time_base"], where
    assert cfg.data_rate == t["data_rate"], where
    assert len(cfg.pmus) == len(t["pmus"]), where
    for p, tp in zip(cfg.pmus, t["pmus"], strict=True):
        at = f"{where} {tp['station']}"
        assert p.station == tp["station"] and p.idcode == tp["idcode"], at
        fmt = tp["format"]
        assert (p.format.freq_float, p.format.analog_float, p.format.phasor_float, p.format.polar) == (
            bool(fmt["freq_float"]),
            bool(fmt["analog_float"]),
            bool(fmt["phasor_float"]),
            bool(fmt["polar"]),
        ), at
        assert [ph.name for ph in p.phasors] == tp["phasors"], at
        assert [a.name for a in p.analogs] == tp["analogs"], at
        assert [n for d in p.digitals for n in d.names] == tp["digitals"], at
        for ph, (factor, unit) in zip(p.phasors, tp["phunit"], strict=True):
            assert ("Ampere" if ph.current else "Volt") == unit, at
            mantissa = int(factor.split("*")[0])
            assert ph.scale == pytest.approx(mantissa * 1e-5, rel=1e-12), at
        assert p.fnom == tp["fnom"] and p.cfgcnt == tp["cfgcnt"], at


@pytest.mark.parametrize("name", CAPTURES)
def test_every_frame_matches_tshark(captures_dir: Path, name: str) -> None:
    fixture = _fixture(name)
    path = _capture(captures_dir, name, fixture)
    ours = _by_flow(_decode(path))
    theirs = _by_flow(fixture["frames"])
    assert set(ours) == set(theirs), "flows differ"
    data_checked = 0
    for flow, expected in theirs.items():
        got = ours[flow]
        assert [type(r["item"]).__name__ for r in got if isinstance(r["item"], Exception)] == [], (
            f"{flow}: decode errors {[str(r['item']) for r in got if isinstance(r['item'], Exception)]}"
        )
        assert len(got) == len(expected), f"{flow}: {len(got)} frames, tshark shows {len(expected)}"
        for r, t in zip(got, expected, strict=True):
            where = f"{name} packet {t['n']} ({flow})"
            assert r["n"] == t["n"], f"{where}: frame ended in packet {r['n']}"
            item = r["item"]
            assert t["crc_ok"], where
            if t["type"] == "data":
                assert isinstance(item, DataFrame), where
                _check_data(item, r["config"], t, where)
                data_checked += 1
            elif t["type"].startswith("cfg"):
                assert isinstance(item, ConfigFrame), where
                _check_config(item, t, where)
            elif t["type"] == "cmd":
                assert isinstance(item, CommandFrame), where
                assert item.command == t["cmd"] and item.idcode == t["idcode"], where
                _check_time(item, t, where)
            else:
                pytest.fail(f"{where}: frame type {t['type']} not expected in these captures")
    assert data_checked == sum(1 for t in fixture["frames"] if t["type"] == "data") > 0


def _data(captures_dir: Path, name: str) -> list[dict]:
    fixture = _fixture(name)
    return [r for r in _decode(_capture(captures_dir, name, fixture)) if isinstance(r["item"], DataFrame)]


def test_sel_tcp_time_base_16777215_second_half_of_each_second_not_shifted(captures_dir: Path) -> None:
    # pyc37 masks FRACSEC to 23 bits, which puts every frame with fraction >= 2**23 half a second early
    name = "C37.118_1PMU_TCP.pcap"
    records = _data(captures_dir, name)
    assert len(records) == 252
    assert {r["config"].time_base for r in records} == {16_777_215}
    late = [r for r in records if r["item"].time.fraction >= 1 << 23]
    assert len(late) > 100
    expected = {t["n"]: t for t in _fixture(name)["frames"] if t["type"] == "data"}
    for r in late:
        f, t = r["item"], expected[r["n"]]
        offset_in_second = f.time.fraction / f.time.time_base
        assert offset_in_second >= 0.5
        assert offset_in_second * 1000 == pytest.approx(t["frac_ms"], abs=MS_TOL)
        assert f.time.seconds == pytest.approx(f.time.soc + offset_in_second, abs=1e-6)
    assert all(r["item"].pmus[0].stat.trigger for r in records)  # SEL sets the trigger bit in every frame
    assert {p.cfgcnt for r in records for p in r["config"].pmus} == {89}


def test_ge_udp_stream_idcode_60_carries_block_idcode_61(captures_dir: Path) -> None:
    records = _data(captures_dir, "C37.118_1PMU_UDP.pcap")
    assert len(records) == 356
    assert {r["item"].idcode for r in records} == {60}
    assert {tuple(p.idcode for p in r["config"].pmus) for r in records} == {(61,)}
    assert {r["flow"] for r in records} == {"udp 192.168.0.60:4713 > 192.168.0.10:4712"}
    # ~100 V secondary voltages, polar float on the wire
    mags = [abs(z) for r in records for z in r["item"].pmus[0].phasors]
    assert 95 < min(mags) and max(mags) < 105


def test_ge_pdc_four_blocks_spanning_tcp_segments(captures_dir: Path) -> None:
    records = _data(captures_dir, "C37.118_4in1PMU_TCP.pcap")
    assert len(records) == 1342
    cfg = records[0]["config"]
    assert [p.idcode for p in cfg.pmus] == [61, 62, 63, 64]
    assert [len(p.phasors) for p in cfg.pmus] == [3, 14, 14, 14]
    assert [len(p.analogs) for p in cfg.pmus] == [0, 8, 4, 0]
    # a frame spans segments when it starts before the chunk (segment) in which it ends
    spanning = [r for r in records if r["offset"] < r["chunk"].stream_offset]
    assert len(spanning) > 300
    # blocks 2-4 are zero filler with FREQ 65.536 Hz and STAT 0 (not flagged as the standard requires)
    assert all(
        r["item"].pmus[1].freq == pytest.approx(65.536) and r["item"].pmus[1].stat == 0 for r in records
    )


def test_non_default_udp_port_capture_is_decoded(captures_dir: Path) -> None:
    records = _data(captures_dir, "C37.118_1PMU_UDP_minimal_otherport.pcap")
    assert [r["flow"] for r in records] == ["udp 192.168.0.60:40713 > 192.168.0.10:4712"]
    assert records[0]["item"].idcode == 60


@pytest.mark.slow
def test_fixtures_are_exactly_what_make_fixtures_sh_produces(captures_dir: Path, tmp_path: Path) -> None:
    """The fixtures come from the recorded command, not from hand edits (needs the same tshark)."""
    tshark = shutil.which("tshark")
    if tshark is None:
        pytest.skip("tshark is not installed (Debian package tshark)")
    version = subprocess.run([tshark, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    recorded = _fixture(CAPTURES[0])["tshark"]
    if version != recorded:
        pytest.skip(f"fixtures were made with {recorded!r}, this is {version!r}")
    env = {
        "PATH": "/usr/bin:/bin",
        "OUT": str(tmp_path),
        "DSE_CAPTURES": str(captures_dir),
        "PYTHON": sys.executable,
    }
    subprocess.run(
        ["sh", str(FIXTURES / "make_fixtures.sh")], env=env, check=True, capture_output=True, timeout=120
    )
    for name in CAPTURES:
        fixture = Path(name).stem + ".json.gz"
        assert (tmp_path / fixture).read_bytes() == (FIXTURES / fixture).read_bytes(), fixture
