"""docker-compose.yml is a valid compose file, publishes nothing beyond 127.0.0.1, and is wired consistently
(estimator -> emulator by default or DSE_PMU, Prometheus -> the estimator's metrics port)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib

import pytest
from external_tools import ROOT
from ruamel.yaml import YAML

COMPOSE = ROOT / "docker-compose.yml"
PYTHON_SERVICES = ("emulator", "estimator", "viewer")
_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


def load_yaml(path):
    return YAML(typ="safe").load(path.read_text())


def interpolate(value, env: dict[str, str]):
    """Compose-style ``${VAR:-default}`` / ``${VAR}`` / ``$$`` interpolation over a loaded document."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(3)
        default = m.group(2) or ""
        return env.get(name) or default

    return _VAR.sub(sub, value)


def compose(env: dict[str, str] | None = None) -> dict:
    return interpolate(load_yaml(COMPOSE), env or {})


def arg_after(command: list[str], flag: str) -> str:
    assert flag in command, f"{flag} missing from {command}"
    return command[command.index(flag) + 1]


def test_compose_file_matches_the_compose_specification():
    proc = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True, text=True, timeout=60,
        env={**os.environ, "NO_COLOR": "1"},
    )
    assert proc.returncode == 0, f"check-jsonschema rejected the file:\n{proc.stdout}\n{proc.stderr}"
    assert "ok" in proc.stdout


def test_compose_has_the_four_services():
    assert set(compose()["services"]) >= {"emulator", "estimator", "prometheus", "viewer"}


@pytest.mark.parametrize("env", [{}, {"DSE_METRICS_PORT": "19108", "PROMETHEUS_PORT": "19090"}],
                         ids=["defaults", "ports-overridden"])
def test_every_published_port_binds_loopback_only(env):
    services = compose(env)["services"]
    published = 0
    for name, svc in services.items():
        assert svc.get("network_mode") != "host", f"{name}: network_mode host would bypass the port bindings"
        for port in svc.get("ports", []):
            published += 1
            if isinstance(port, dict):
                assert port.get("host_ip") == "127.0.0.1", f"{name}: {port} does not bind 127.0.0.1"
            else:
                assert re.fullmatch(r"127\.0\.0\.1:\d+:\d+(/(tcp|udp))?", str(port)), (
                    f"{name}: port {port!r} must be written 127.0.0.1:HOST:CONTAINER"
                )
    assert published >= 4, "expected the metrics, Prometheus and the viewer's two ports to be published"


def test_estimator_reads_the_emulator_by_default():
    estimator = compose()["services"]["estimator"]
    emulator = compose()["services"]["emulator"]
    pmu = arg_after(estimator["command"], "--pmu")
    host, port = pmu.rsplit(":", 1)
    assert host == "emulator"
    assert port == arg_after(emulator["command"], "--port")
    assert arg_after(estimator["command"], "--transport") == "tcp"


def test_estimator_follows_the_documented_environment_variables():
    env = {"DSE_PMU": "192.0.2.10:4712", "DSE_TRANSPORT": "tcp-udp", "DSE_IDCODE": "7", "DSE_NOISE": "none"}
    command = compose(env)["services"]["estimator"]["command"]
    assert arg_after(command, "--pmu") == "192.0.2.10:4712"
    assert arg_after(command, "--transport") == "tcp-udp"
    assert arg_after(command, "--idcode") == "7"
    assert arg_after(command, "--noise") == "none"
    readme = (ROOT / "README.md").read_text()
    for var in env:
        assert var in readme, f"README.md does not document {var}"


def test_prometheus_scrapes_the_estimator_metrics_port():
    services = compose()["services"]
    metrics = arg_after(services["estimator"]["command"], "--metrics")
    metrics_port = metrics.rsplit(":", 1)[1]
    config = load_yaml(ROOT / "prometheus.yml")
    targets = [t for job in config["scrape_configs"] for sc in job.get("static_configs", [])
               for t in sc["targets"]]
    assert f"estimator:{metrics_port}" in targets
    mounts = services["prometheus"]["volumes"]
    assert any(str(m).startswith("./prometheus.yml:") for m in mounts), "prometheus.yml is not mounted"


def test_python_services_build_from_one_dockerfile_with_the_base_image_argument():
    services = compose({"BASE_IMAGE": "localhost/some-base:1"})["services"]
    for name in PYTHON_SERVICES:
        build = services[name]["build"]
        assert build["dockerfile"] == "Dockerfile", name
        assert build["args"]["BASE_IMAGE"] == "localhost/some-base:1", name
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", dockerfile, re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", dockerfile, re.M)


def test_estimator_config_streams_the_dashboard_to_the_viewer_service():
    services = compose()["services"]
    mounts = [str(m) for m in services["estimator"]["volumes"]]
    config_mount = next(m for m in mounts if m.endswith(":/etc/dse-stream/estimator.toml:ro"))
    assert arg_after(services["estimator"]["command"], "--config") == "/etc/dse-stream/estimator.toml"
    host_file = ROOT / config_mount.split(":", 1)[0]
    grpc = tomllib.loads(host_file.read_text())["outputs"]["grpc"]
    m = re.fullmatch(r"rerun\+http://([a-z]+):(\d+)/proxy", grpc)
    assert m, grpc
    assert m.group(1) in services
    assert m.group(2) == arg_after(services[m.group(1)]["command"], "--port")
