"""`dse-stream decode`: print each C37.118 frame of a capture or raw byte-stream file as a line of JSON.

The file is read by `capture.py` (pcap / pcapng: TCP reassembled per connection, UDP one frame per
datagram, any ports; anything else: a raw byte stream) and decoded by the sans-IO codec. Each TCP
direction and the raw file get their own `StreamDecoder`; a configuration frame seen in any flow is
also made known to every other flow's decoder, so data sent by UDP can be decoded with a configuration
that came over TCP (the TCP/UDP split).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Iterator
from typing import Any, TextIO

from .capture import CaptureError, CaptureReader, Chunk, Flow
from .errors import C37118Error
from .frames import (
    Cfg3Fragment,
    Command,
    CommandFrame,
    ConfigFrame,
    DataFrame,
    HeaderFrame,
    PmuConfig,
    Stat,
    Timestamp,
)
from .stream import StreamDecoder

FRAME_TYPES = ("data", "cfg1", "cfg2", "cfg3", "header", "cmd", "error")

_DESCRIPTION = """\
Decode IEEE C37.118 (2005 and 2011) frames from FILE and print one JSON object per frame, one per line.

FILE is a .pcap or .pcapng capture (Ethernet, Linux cooked, raw IP or loopback link layer) or a raw
byte-stream file (e.g. what `nc HOST 4712 > FILE` recorded); the type is detected from the content.
In a capture, each TCP connection is reassembled per direction (ordered by sequence number,
retransmissions and overlaps dropped) and each UDP datagram is one frame, on any port. "-" reads stdin.

Every object has "type" (data, cfg1, cfg2, cfg3, header, cmd or error), "idcode", "time" (UNIX
seconds, float), "soc", "fraction" and "time_base" (time = soc + fraction / time_base), "time_quality"
(the FRACSEC time-quality code and the leap-second flags as the standard defines them: leap_direction
true = the pending leap second is deleted) and "source" (the flow, the frame's byte offset in that
flow's reassembled stream, and the packet number and capture time of the packet it ended in).
Data frames add "pmus": per PMU block its "station", "idcode", "stat" (the raw word and every field),
"phasors" as [re, im] in volts / amperes, "freq" (Hz), "rocof" (Hz/s), "analogs" (scaled) and
"digitals" (16-bit words). Configuration frames add "time_base", "data_rate" and per PMU block the
format, channel names and units, FNOM, CFGCNT (and the CFG-3 extras). An undecodable frame gives
{"type": "error", "error": {"kind", "message", "offset"}} where offset is the byte offset in its flow
(in the file, for a raw file). JSON has no NaN or infinity: missing values (the 0x8000 filler or a
float NaN) and unspecified CFG-3 locations print as null.
"""

_EPILOG = """\
examples:
  dse-stream decode capture.pcapng
  dse-stream decode --type data --limit 10 capture.pcap
  dse-stream decode --port 4712 --summary capture.pcap | jq .pmus[0].freq
exit status: 0 when the file was read (even if some frames were bad; see --strict), 1 with --strict
and any undecodable frame, 2 when the file cannot be read.
"""


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `decode` subcommand to the `dse-stream` parser."""
    parser = subparsers.add_parser(
        "decode",
        help="print the C37.118 frames in a .pcap/.pcapng capture or raw byte stream as JSON lines",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "file", metavar="FILE", help='capture (.pcap/.pcapng) or raw byte-stream file; "-" reads stdin'
    )
    parser.add_argument(
        "--type",
        dest="types",
        action="append",
        choices=FRAME_TYPES,
        metavar="TYPE",
        help=f"print only frames of this type (repeatable; one of: {', '.join(FRAME_TYPES)}); default: all",
    )
    parser.add_argument(
        "--port",
        type=int,
        action="append",
        metavar="N",
        help="only flows with this TCP/UDP port at either end (repeatable); default: every port",
    )
    parser.add_argument("--limit", type=int, metavar="N", help="stop after printing N objects")
    parser.add_argument(
        "--pretty", action="store_true", help="indent the JSON (each object over several lines)"
    )
    parser.add_argument(
        "--no-source", action="store_true", help='leave out the "source" member (flow, packet, capture time)'
    )
    parser.add_argument(
        "--summary",
        action="store_true",
        help="at the end, write frame counts by type, error counts by kind and the capture reader's "
        "statistics (retransmitted bytes, gaps, ...) as one JSON object to stderr",
    )
    parser.add_argument(
        "--strict", action="store_true", help="exit with status 1 if any frame could not be decoded"
    )
    parser.set_defaults(func=run)
    return parser


# ------------------------------------------------------------------------------------------------ JSON shapes


def _num(x: float) -> float | None:
    """JSON-safe float: NaN and infinities become null."""
    return x if math.isfinite(x) else None


def time_json(t: Timestamp) -> dict[str, Any]:
    return {
        "time": t.seconds,
        "soc": t.soc,
        "fraction": t.fraction,
        "time_base": t.time_base,
        "time_quality": {
            "code": t.quality,
            "leap_direction": t.leap_direction,
            "leap_occurred": t.leap_occurred,
            "leap_pending": t.leap_pending,
        },
    }


def stat_json(stat: Stat) -> dict[str, Any]:
    return {
        "word": int(stat),
        "data_error": stat.data_error,
        "sync_error": stat.sync_error,
        "sorting": stat.sorting,
        "trigger": stat.trigger,
        "config_change": stat.config_change,
        "data_modified": stat.data_modified,
        "time_quality": stat.time_quality,
        "unlocked_time": stat.unlocked_time,
        "trigger_reason": stat.trigger_reason,
    }


def _pmu_config_json(p: PmuConfig, kind: int) -> dict[str, Any]:
    out: dict[str, Any] = {
        "station": p.station,
        "idcode": p.idcode,
        "format": {
            "phasor_float": p.format.phasor_float,
            "polar": p.format.polar,
            "freq_float": p.format.freq_float,
            "analog_float": p.format.analog_float,
        },
        "phasors": [
            {"name": ph.name, "unit": "A" if ph.current else "V", "scale": ph.scale}
            | ({"angle_offset": ph.angle_offset, "component": ph.component} if kind == 3 else {})
            for ph in p.phasors
        ],
        "analogs": [
            {"name": a.name, "kind": a.kind, "scale": a.scale} | ({"offset": a.offset} if kind == 3 else {})
            for a in p.analogs
        ],
        "digitals": [{"names": list(d.names), "normal": d.normal, "valid": d.valid} for d in p.digitals],
        "fnom": p.fnom,
        "cfgcnt": p.cfgcnt,
    }
    if kind == 3:
        out |= {
            "g_pmu_id": p.g_pmu_id.hex(),
            "lat": _num(p.lat),
            "lon": _num(p.lon),
            "elev": _num(p.elev),
            "svc_class": p.svc_class,
            "window": p.window,
            "grp_dly": p.grp_dly,
        }
    return out


def frame_json(frame: Any, config: ConfigFrame | None = None) -> dict[str, Any]:
    """One decoded frame (or a C37118Error) as the JSON-able dict the decode command prints.

    config: the configuration a data frame was decoded with (gives station names and block IDCODEs).
    """
    if isinstance(frame, C37118Error):
        error = {"kind": frame.kind, "message": frame.message, "offset": frame.offset}
        return {"type": "error", "error": error}
    if isinstance(frame, DataFrame):
        pmus = []
        for i, block in enumerate(frame.pmus):
            cfg = config.pmus[i] if config is not None and i < len(config.pmus) else None
            pmus.append(
                {
                    "station": cfg.station if cfg else None,
                    "idcode": cfg.idcode if cfg else None,
                    "stat": stat_json(block.stat),
                    "phasors": [[_num(z.real), _num(z.imag)] for z in block.phasors],
                    "freq": _num(block.freq),
                    "rocof": _num(block.rocof),
                    "analogs": [_num(a) for a in block.analogs],
                    "digitals": list(block.digitals),
                }
            )
        return {
            "type": "data",
            "idcode": frame.idcode,
            **time_json(frame.time),
            "version": frame.version,
            "pmus": pmus,
        }
    if isinstance(frame, ConfigFrame):
        return {
            "type": f"cfg{frame.kind}",
            "idcode": frame.idcode,
            **time_json(frame.time),
            "version": frame.version,
            "data_rate": frame.data_rate,
            "pmus": [_pmu_config_json(p, frame.kind) for p in frame.pmus],
        }
    if isinstance(frame, HeaderFrame):
        return {
            "type": "header",
            "idcode": frame.idcode,
            **time_json(frame.time),
            "version": frame.version,
            "text": frame.text,
        }
    if isinstance(frame, CommandFrame):
        try:
            name = Command(frame.command).name
        except ValueError:
            name = None
        out = {
            "type": "cmd",
            "idcode": frame.idcode,
            **time_json(frame.time),
            "version": frame.version,
            "command": frame.command,
            "name": name,
        }
        if frame.extended:
            out["extended"] = frame.extended.hex()
        return out
    if isinstance(frame, Cfg3Fragment):  # only if the decoder hands a fragment through
        return {
            "type": "cfg3",
            "idcode": frame.idcode,
            **time_json(frame.time),
            "version": frame.version,
            "cont_idx": frame.cont_idx,
            "fragment_bytes": len(frame.payload),
        }
    raise TypeError(f"not a C37.118 frame: {type(frame).__name__}")


# --------------------------------------------------------------------------------------------------- decoding


class CaptureDecoder:
    """Decode every frame of a capture: one `StreamDecoder` per flow, configurations shared across flows.

    Iterating yields ``(chunk, offset, item, config)``: the chunk in which the frame ended, the frame's
    byte offset in its flow (0 for a UDP datagram), the frame or C37118Error, and (for data frames) the
    configuration it was decoded with. At the end, a frame cut short in any flow comes as an error.
    """

    def __init__(self, reader: CaptureReader, ports: set[int] | None = None) -> None:
        self.reader = reader
        self.ports = ports
        self.decoders: dict[Flow, StreamDecoder] = {}
        self.configs: dict[int, ConfigFrame] = {}

    def _wanted(self, flow: Flow) -> bool:
        if not self.ports:
            return True
        return any(end is not None and end[1] in self.ports for end in (flow.src, flow.dst))

    def __iter__(self) -> Iterator[tuple[Chunk, int, Any, ConfigFrame | None]]:
        for chunk in self.reader:
            if not self._wanted(chunk.flow):
                continue
            decoder = self.decoders.get(chunk.flow)
            if decoder is None:
                decoder = self.decoders[chunk.flow] = StreamDecoder()
                for cfg in self.configs.values():
                    decoder.add_config(cfg)
            if chunk.flow.transport == "udp":  # one datagram = one frame
                one = decoder.decode(chunk.data, 0)
                items: list[tuple[int, Any]] = [] if one is None else [(0, one)]
            else:
                # Bytes missing from the capture (chunk.gap) are not marked to the decoder: the frame
                # they cut fails its CRC and the decoder resynchronises, one error for one lost frame.
                items = decoder.feed_with_offsets(chunk.data)
            for offset, item in items:
                config = None
                if isinstance(item, ConfigFrame):
                    self._share(item, decoder)
                elif isinstance(item, DataFrame):
                    config = decoder.configs.get(item.idcode)
                yield chunk, offset, item, config
        for flow, decoder in self.decoders.items():
            for offset, item in decoder.finish_with_offsets():
                config = decoder.configs.get(item.idcode) if isinstance(item, DataFrame) else None
                yield Chunk(flow, b"", 0, 0.0), offset, item, config

    def _share(self, cfg: ConfigFrame, origin: StreamDecoder) -> None:
        if cfg.kind == 1:
            return  # CFG-1 says what a PMU can send, not what it sends
        self.configs[cfg.idcode] = cfg
        for decoder in self.decoders.values():
            if decoder is not origin:
                decoder.add_config(cfg)


def _source_json(chunk: Chunk, offset: int) -> dict[str, Any]:
    src: dict[str, Any] = {"flow": str(chunk.flow), "offset": offset}
    if chunk.flow.transport != "file" and chunk.packet:
        src["packet"] = chunk.packet
        src["capture_time"] = chunk.time
    return src


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    source = sys.stdin.buffer if args.file == "-" else args.file
    reader = CaptureReader(source)
    types = set(args.types or FRAME_TYPES)
    counts: Counter[str] = Counter()
    error_kinds: Counter[str] = Counter()
    printed = 0
    indent = 2 if args.pretty else None
    try:
        for chunk, offset, item, config in CaptureDecoder(reader, set(args.port) if args.port else None):
            obj = frame_json(item, config)
            counts[obj["type"]] += 1
            if obj["type"] == "error":
                error_kinds[obj["error"]["kind"]] += 1
            if obj["type"] not in types:
                continue
            if not args.no_source:
                obj["source"] = _source_json(chunk, offset)
            out.write(json.dumps(obj, indent=indent, allow_nan=False) + "\n")
            printed += 1
            if args.limit is not None and printed >= args.limit:
                break
    except (OSError, CaptureError) as exc:
        err.write(f"dse-stream decode: {args.file}: {exc}\n")
        return 2
    except BrokenPipeError:  # e.g. piped into `head`
        return 0
    if args.summary:
        summary = {
            "file": str(args.file),
            "kind": reader.kind,
            "frames": dict(counts),
            "errors": dict(error_kinds),
            "capture": vars(reader.stats),
        }
        err.write(json.dumps(summary) + "\n")
    return 1 if args.strict and counts["error"] else 0
