"""A real Prometheus server, configured from the repo's prometheus.yml, scrapes a running `dse-stream run`
fed by `pmu-emulator serve` (all on 127.0.0.1) and answers a PromQL query on the processing-time histogram."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from external_tools import ROOT, free_ports, stop_process, tail, unavailable, wait_until
from ruamel.yaml import YAML

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

JOB = "dse-stream"
P99_QUERY = "histogram_quantile(0.99, sum by (le) (rate(dse_processing_seconds_bucket[10s])))"


def prometheus_binary() -> str:
    debian = Path("/usr/bin/prometheus")
    found = shutil.which("prometheus") or (str(debian) if debian.exists() else None)
    if not found:
        unavailable("the prometheus binary is not installed (Debian: apt-get install prometheus)")
    return found


def scrape_config_for(metrics_port: int) -> dict:
    """The repo's prometheus.yml with the estimator job aimed at this test's daemon, scraped every second."""
    config = YAML(typ="safe").load((ROOT / "prometheus.yml").read_text())
    jobs = [job for job in config["scrape_configs"] if job["job_name"] == JOB]
    assert jobs, f"prometheus.yml has no scrape job named {JOB!r}"
    for job in jobs:
        for static in job["static_configs"]:
            static["targets"] = [f"127.0.0.1:{metrics_port}"]
    config.setdefault("global", {})
    config["global"]["scrape_interval"] = "1s"
    config["global"]["evaluation_interval"] = "1s"
    return config


def promql(port: int, query: str) -> list[dict]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": query})
    with urllib.request.urlopen(url, timeout=5) as resp:
        body = json.load(resp)
    assert body["status"] == "success", body
    return body["data"]["result"]


def finite_number(port: int, query: str) -> float | None:
    result = promql(port, query)
    if not result:
        return None
    value = float(result[0]["value"][1])
    return value if math.isfinite(value) else None


def spawn(argv: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(argv, stdout=log.open("wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True, cwd=ROOT)


def test_prometheus_answers_a_quantile_query_on_the_daemon_processing_time(tmp_path):
    prometheus = prometheus_binary()
    pmu_port, metrics_port, prom_port = free_ports(3)
    config_file = tmp_path / "prometheus.yml"
    config_file.write_text(json.dumps(scrape_config_for(metrics_port), indent=1))  # JSON is YAML
    procs: dict[str, tuple[subprocess.Popen, Path]] = {}

    def alive() -> str | None:
        for name, (proc, log) in procs.items():
            if proc.poll() is not None:
                return f"{name} exited with code {proc.returncode}:\n{tail(log)}"
        return None

    try:
        log = tmp_path / "emulator.log"
        procs["pmu-emulator serve"] = (spawn(
            [sys.executable, "-m", "pmu_emulator.cli", "serve", "--host", "127.0.0.1",
             "--port", str(pmu_port), "--duration", "150"], log), log)
        log = tmp_path / "daemon.log"
        procs["dse-stream run"] = (spawn(
            [sys.executable, "-m", "dse_stream.cli", "run", "--pmu", f"127.0.0.1:{pmu_port}",
             "--noise", "paper", "--metrics", f"127.0.0.1:{metrics_port}", "--duration", "150"], log), log)
        log = tmp_path / "prometheus.log"
        procs["prometheus"] = (spawn(
            [prometheus, f"--config.file={config_file}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{prom_port}"], log), log)

        def ready() -> bool | None:
            with urllib.request.urlopen(f"http://127.0.0.1:{prom_port}/-/ready", timeout=2) as resp:
                return True if resp.status == 200 else None

        wait_until("Prometheus to be ready", ready, timeout=60, alive=alive)
        up = wait_until(f"Prometheus to scrape the daemon (up{{job={JOB!r}}} == 1)",
                        lambda: finite_number(prom_port, f'up{{job="{JOB}"}} == 1'), timeout=90, alive=alive)
        assert up == 1.0
        frames = wait_until("frames flowing through the daemon, as Prometheus sees them",
                            lambda: finite_number(prom_port, "increase(dse_frames_processed_total[10s]) > 0"),
                            timeout=60, alive=alive)
        assert frames > 0
        p99 = wait_until(f"a number from {P99_QUERY}", lambda: finite_number(prom_port, P99_QUERY),
                         timeout=60, alive=alive)
        # Per-frame processing time in seconds: positive, and far below a second on any machine.
        assert 0.0 < p99 < 1.0, p99
    finally:
        for proc, _log in reversed(list(procs.values())):
            stop_process(proc)
