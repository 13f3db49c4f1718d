"""The per-estimate gauges are computed at scrape time from the latest estimates handed over."""

import math

import numpy as np
from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from dse_stream.service.metrics import Metrics


def scrape(m: Metrics) -> dict[tuple, float]:
    text = generate_latest(m.registry).decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for fam in text_string_to_metric_families(text)
        for s in fam.samples
    }


def key(name: str, **labels: str) -> tuple:
    return name, tuple(sorted(labels.items()))


def test_bound_series_read_zero_then_the_latest_estimate():
    m = Metrics()
    m.bind_generators([("gen2", "ukf"), ("gen2", "enkf")])
    s = scrape(m)
    assert s[key("dse_state_estimate", generator="gen2", filter="enkf", state="eq1")] == 0.0
    assert s[key("dse_nis", generator="gen2", filter="ukf")] == 0.0
    assert s[key("dse_state_truth", generator="gen2", state="delta")] == 0.0
    mean = np.array([0.5, 1e-4, 1.1, 0.3])
    m.publish_estimate("gen2", "ukf", mean, np.full(4, 1e-6), 1.7, np.full(4, 2e-6))
    m.publish_truth("gen2", np.array([0.51, 0.0, 1.09, 0.31]))
    s = scrape(m)
    assert s[key("dse_state_estimate", generator="gen2", filter="ukf", state="eq1")] == 1.1
    assert s[key("dse_state_variance", generator="gen2", filter="ukf", state="delta")] == 1e-6
    assert s[key("dse_nis", generator="gen2", filter="ukf")] == 1.7
    assert s[key("dse_mse", generator="gen2", filter="ukf", state="ed1")] == 2e-6
    assert s[key("dse_state_truth", generator="gen2", state="ed1")] == 0.31
    assert s[key("dse_state_estimate", generator="gen2", filter="enkf", state="eq1")] == 0.0


def test_a_nan_keeps_the_last_number_shown_and_unbound_generators_are_not_published():
    m = Metrics()
    m.bind_generators([("gen2", "ukf")])
    m.publish_estimate("gen2", "ukf", np.zeros(4), np.ones(4), 2.5, np.array([1.0, math.nan, 3.0, 4.0]))
    assert scrape(m)[key("dse_mse", generator="gen2", filter="ukf", state="delta")] == 1.0
    # a frame without an update (NaN NIS) and without truth for delta
    m.publish_estimate("gen2", "ukf", np.zeros(4), np.ones(4), math.nan, np.array([math.nan, 5.0, 3.0, 4.0]))
    s = scrape(m)
    assert s[key("dse_nis", generator="gen2", filter="ukf")] == 2.5
    assert s[key("dse_mse", generator="gen2", filter="ukf", state="delta")] == 1.0
    assert s[key("dse_mse", generator="gen2", filter="ukf", state="omega")] == 5.0
    m.publish_truth("gen9", np.zeros(4))  # never bound: ignored
    assert not any(labels and dict(labels).get("generator") == "gen9" for _, labels in scrape(m))
