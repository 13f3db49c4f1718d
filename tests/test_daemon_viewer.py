"""`--viewer`: the Rerun web viewer and its gRPC server listen on loopback only, serve the viewer page,
and go away with the daemon."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
import urllib.request

import pytest
from daemon_support import daemon_argv, emulator_argv, final_report, finish, spawn, wait_for_line
from external_tools import free_ports, stop_process

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:  # 0A = LISTEN
                found.add(addr)
    return found


def start_with_viewer(tmp_path, procs: list) -> tuple:
    """An emulator and a daemon serving the web viewer on free ports; returns ``(daemon, its log, web
    port, gRPC port)`` once the viewer is up. Both processes go into ``procs``."""
    web, grpc = free_ports(2)
    cfg = tmp_path / "viewer.toml"
    cfg.write_text(f"[outputs]\nviewer = true\nviewer_port = {web}\nviewer_grpc_port = {grpc}\n")
    emu = spawn(emulator_argv("--port", "0", "--duration", "100"), tmp_path / "emu.log")
    procs.append(emu)
    port = int(wait_for_line(tmp_path / "emu.log", r"on 127\.0\.0\.1:(\d+)", emu).group(1))
    dlog = tmp_path / "daemon.log"
    argv = daemon_argv("--config", str(cfg), "--pmu", f"127.0.0.1:{port}", "--duration", "90")
    daemon = spawn(argv, dlog)
    procs.append(daemon)
    wait_for_line(dlog, r"rerun web viewer on http://127\.0\.0\.1:", daemon, timeout=60)
    return daemon, dlog, web, grpc


def test_web_viewer_is_served_on_loopback_only_and_stops_with_the_daemon(tmp_path):
    procs = []
    try:
        daemon, dlog, web, grpc = start_with_viewer(tmp_path, procs)
        wait_for_line(dlog, r"bound 3 generator", daemon, timeout=60)
        for p in (web, grpc):
            assert listening_addresses(p) == {"0100007F"}, (p, listening_addresses(p))  # 127.0.0.1 only
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            page = resp.read().decode(errors="replace")
        assert resp.status == 200 and "<html" in page.lower()
        daemon.send_signal(signal.SIGINT)
        assert finish(daemon, 30) == 0
        assert final_report(dlog)["processed"] > 0
        for p in (web, grpc):
            with socket.socket() as s:
                assert s.connect_ex(("127.0.0.1", p)) != 0, f"port {p} still open after the daemon stopped"
    finally:
        for p in procs:
            stop_process(p)


def test_web_viewer_goes_away_when_the_daemon_is_killed_outright(tmp_path):
    procs = []
    grpc = None
    try:
        daemon, _, _, grpc = start_with_viewer(tmp_path, procs)
        assert listening_addresses(grpc)
        daemon.kill()  # SIGKILL: no clean-up code runs in the daemon
        daemon.wait(10)
        deadline = time.monotonic() + 15
        while listening_addresses(grpc) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not listening_addresses(grpc), "the viewer outlived the killed daemon"
    finally:
        for p in procs:
            stop_process(p)
        if grpc is not None:  # never leave a viewer behind, whatever happened above
            subprocess.run(["pkill", "-f", "--", f"--port {grpc}"], check=False)
