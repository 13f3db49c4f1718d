"""The Rerun dashboard, fed from a worker thread (never from the estimation path).

Entity layout, all on the ``pmu_time`` timeline (the frames' own timestamps):

- ``/{gen}/state/{delta|omega|eq1|ed1}/{truth|<filter>}``   the states (rad, pu, pu, pu)
- ``/{gen}/sq_err/{state}/{filter}``                        squared error against the truth
- ``/{gen}/power/{P|Q}/{raw|noisy}``                        terminal P and Q (pu) as decoded and as filtered
- ``/timing/processing_ms`` and ``/timing/deadline_ms``     per-frame processing time against the deadline

The blueprint has one tab per generator: a grid of the four states, a grid of their squared errors, P, Q and
the processing time. Records are batched in the worker and sent with ``send_columns``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dse_stream.estimation.model import STATE_NAMES, STATE_UNITS
from dse_stream.service.pipeline import FrameOutcome

log = logging.getLogger(__name__)

TIMELINE = "pmu_time"


@dataclass(frozen=True)
class ViewerFrame:
    """What the viewer needs from one frame: its outcome and its processing time (s)."""

    outcome: FrameOutcome
    processing_s: float


@dataclass(frozen=True)
class ViewerLayout:
    """Sent when the binding changes: rebuilds the blueprint."""

    generators: tuple[str, ...]
    filters: tuple[str, ...]
    deadline_s: float


def blueprint(generators: tuple[str, ...], filters: tuple[str, ...]) -> Any:
    """One tab per generator: states, squared errors, P and Q, and processing time."""
    import rerun.blueprint as rrb

    tabs = []
    for g in generators:
        states = [
            rrb.TimeSeriesView(origin=f"/{g}/state/{s}", name=f"{g} {s} ({u})")
            for s, u in zip(STATE_NAMES, STATE_UNITS, strict=True)
        ]
        errors = [
            rrb.TimeSeriesView(origin=f"/{g}/sq_err/{s}", name=f"{g} {s} squared error") for s in STATE_NAMES
        ]
        bottom = [
            rrb.TimeSeriesView(origin=f"/{g}/power/P", name=f"{g} P (pu) raw and noisy"),
            rrb.TimeSeriesView(origin=f"/{g}/power/Q", name=f"{g} Q (pu) raw and noisy"),
            rrb.TimeSeriesView(origin="/timing", name="processing time (ms) vs deadline"),
        ]
        tabs.append(
            rrb.Vertical(
                rrb.Grid(*states, grid_columns=2),
                rrb.Grid(*errors, grid_columns=4),
                rrb.Horizontal(*bottom),
                row_shares=[3, 1, 1.5],
                name=g,
            )
        )
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


class RerunSink:
    """A :class:`~dse_stream.service.sinks.Sink` that logs to a Rerun recording.

    ``rrd``: write a file; ``grpc``: stream to a viewer's gRPC URL (e.g. the one :class:`WebViewer` serves).
    Both may be given.
    """

    def __init__(
        self, rrd: str = "", grpc: str = "", application_id: str = "dse-stream", flush_s: float = 0.5
    ) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        sinks = []
        if rrd:
            sinks.append(rr.FileSink(rrd))
        if grpc:
            sinks.append(rr.GrpcSink(grpc))
        self.rec.set_sinks(*sinks)
        self.deadline_s = 1.0 / 60.0
        self.samples: dict[str, int] = defaultdict(int)
        self.flush_s = flush_s
        self._pending: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
        self._last_flush = time.monotonic()

    def write(self, batch: list[Any]) -> None:
        """Adds the records to the pending columns; sends them every ``flush_s`` seconds (few, large
        chunks instead of one tiny chunk per frame and series)."""

        def add(path: str, t: float, v: float) -> None:
            ts, vs = self._pending[path]
            ts.append(t)
            vs.append(v)

        for item in batch:
            if isinstance(item, ViewerLayout):
                self._flush()
                self.deadline_s = item.deadline_s
                self.rec.send_blueprint(blueprint(item.generators, item.filters))
                continue
            o = item.outcome
            t = o.t
            add("timing/processing_ms", t, item.processing_s * 1e3)
            add("timing/deadline_ms", t, self.deadline_s * 1e3)
            for gf in o.generators:
                g = gf.generator
                m = gf.measurement
                add(f"{g}/power/P/raw", t, m.pt)
                add(f"{g}/power/Q/raw", t, m.qt)
                add(f"{g}/power/P/noisy", t, float(gf.noisy_pq[0]))
                add(f"{g}/power/Q/noisy", t, float(gf.noisy_pq[1]))
                for k, s in enumerate(STATE_NAMES):
                    if not np.isnan(m.truth[k]):
                        add(f"{g}/state/{s}/truth", t, float(m.truth[k]))
                for e in gf.estimates:
                    for k, s in enumerate(STATE_NAMES):
                        add(f"{g}/state/{s}/{e.filter}", t, float(e.mean[k]))
                        if e.sq_err is not None and not np.isnan(e.sq_err[k]):
                            add(f"{g}/sq_err/{s}/{e.filter}", t, float(e.sq_err[k]))
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._flush()

    def _flush(self) -> None:
        rr = self.rr
        series, self._pending = self._pending, defaultdict(lambda: ([], []))
        self._last_flush = time.monotonic()
        for path, (ts, vs) in series.items():
            self.rec.send_columns(
                path,
                indexes=[rr.TimeColumn(TIMELINE, timestamp=np.asarray(ts))],
                columns=rr.Scalars.columns(scalars=np.asarray(vs)),
            )
            self.samples[path] += len(ts)

    def close(self) -> None:
        self._flush()
        self.rec.flush()
        self.rec.disconnect()


class WebViewer:
    """The Rerun web viewer and its gRPC server, served on ``host`` (loopback by default).

    Runs the ``rerun`` viewer binary of this environment as a child process in its own process group,
    because the SDK's own web server binds every interface; ``rerun --serve-web --bind`` binds only the
    given address. ``close`` ends that group (the ``rerun`` script in ``bin/`` is a wrapper that starts the
    binary as its own child). On Linux the child is also started under ``setpriv --pdeathsig TERM``, so
    it ends with the daemon even when the daemon is killed without a chance to call ``close``.
    """

    def __init__(self, host: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876) -> None:
        self.grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
        self.web_url = f"http://{host}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc_port}%2Fproxy"
        argv = ["--serve-web", "--bind", host, "--web-viewer-port", str(web_port), "--port", str(grpc_port)]
        setpriv = shutil.which("setpriv") if sys.platform.startswith("linux") else None
        guard = [setpriv, "--pdeathsig", "TERM", "--"] if setpriv else []
        self.proc = subprocess.Popen(
            [*guard, rerun_executable(), *argv],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    def wait_ready(self, timeout: float = 10.0) -> bool:
        """True once the gRPC port accepts connections (False if the process died or time ran out)."""
        import socket

        host, port = self.grpc_url.split("//")[1].split("/")[0].rsplit(":", 1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.proc.poll() is None:
            try:
                with socket.create_connection((host, int(port)), timeout=0.2):
                    return True
            except OSError:
                time.sleep(0.1)
        return False

    def close(self) -> None:
        """SIGTERM to the viewer's process group, SIGKILL if it is still there after 5 s."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(5)
                return
            except subprocess.TimeoutExpired:
                continue


def rerun_executable() -> str:
    """The viewer binary shipped with rerun-sdk, else the ``rerun`` command on PATH or beside Python."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
