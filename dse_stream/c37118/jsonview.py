"""C37.118 frames as JSON-ready dicts: what `dse-stream decode` prints, one object per frame.

Pure functions from the codec's frame dataclasses to plain dicts (no I/O). Missing values (the 0x8000
filler or a float NaN) and unspecified CFG-3 locations become None, since JSON has no NaN or infinity.
"""

from __future__ import annotations

import math
from typing import Any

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
