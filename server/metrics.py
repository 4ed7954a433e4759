"""Prometheus metrics of one server (its own registry, so that tests can build several)."""

from __future__ import annotations

from typing import Iterable, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.metrics_core import Metric
from prometheus_client.parser import text_string_to_metric_families

# Seconds: from a few milliseconds (models, novelty) to minutes (large plans on a CPU).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)
SAMPLE_BUCKETS = (1, 8, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384)
REQUEST_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)
ITERATION_BUCKETS = (1, 2, 3, 5, 10, 20, 30, 50, 100, 200)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """The server's counters, gauges and histograms, all in :attr:`registry`."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "wmvae_requests", "Requests answered, by operation, transport and status code.",
            ["operation", "transport", "code"], registry=r,
        )
        self.latency = Histogram(
            "wmvae_request_latency_seconds", "Time from arrival to answer, by operation, transport and status code.",
            ["operation", "transport", "code"], buckets=LATENCY_BUCKETS, registry=r,
        )
        self.queue_depth = Gauge("wmvae_queue_depth", "Requests waiting for the engine, by kind (plan, job).", ["kind"], registry=r)
        self.active_plans = Gauge("wmvae_active_plans", "Plans admitted and iterating, by model.", ["model"], registry=r)
        self.step_samples = Histogram(
            "wmvae_step_samples", "CEM samples in one world-model batch (one planner.step).",
            ["model"], buckets=SAMPLE_BUCKETS, registry=r,
        )
        self.step_requests = Histogram(
            "wmvae_step_requests", "Plans sharing one world-model batch (one planner.step).",
            ["model"], buckets=REQUEST_BUCKETS, registry=r,
        )
        self.step_seconds = Histogram(
            "wmvae_step_seconds", "Duration of one planner.step.", ["model"], buckets=LATENCY_BUCKETS, registry=r,
        )
        self.encode_images = Histogram(
            "wmvae_encode_batch_images", "Images in one shared encoder batch.", ["model"], buckets=REQUEST_BUCKETS, registry=r,
        )
        self.plan_iterations = Histogram(
            "wmvae_plan_iterations", "CEM iterations of each finished plan.", ["model"], buckets=ITERATION_BUCKETS, registry=r,
        )
        self.rejected = Counter(
            "wmvae_engine_rejected",
            "Requests refused or ended early, by reason: queue_full, late (refused: it could not finish by its "
            "deadline behind the work ahead), deadline (its deadline passed or could not be met even alone), "
            "cancelled (the client went away).",
            ["reason"], registry=r,
        )

        self.connections_closed = Counter(
            "wmvae_connections_closed", "Connections the server closed, by transport and reason "
            "(read_timeout: a request that did not arrive in time; max_connections: over the cap).",
            ["transport", "reason"], registry=r,
        )
        self.memory_budget = Gauge("wmvae_memory_budget_bytes", "The server's memory budget for request work.", registry=r)
        self.memory_reserved = Gauge(
            "wmvae_memory_reserved_bytes", "Estimated working set of the admitted plans (server.budget).", registry=r,
        )

    def observe_request(self, operation: str, transport: str, code: str, seconds: float) -> None:
        """Count one answered request and its latency."""
        self.requests.labels(operation, transport, code).inc()
        self.latency.labels(operation, transport, code).observe(seconds)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric."""
        return generate_latest(self.registry)


def merge_expositions(texts: Mapping[str, bytes], label: str = "replica") -> bytes:
    """Several servers' Prometheus texts as one, each sample labelled ``label="<key>"``.

    For one ``/metrics`` over replicas (``server/ray_serve.py``): the families of every text are
    merged by name, so each metric has one HELP and TYPE line and a sample per replica and
    label set. ``texts`` maps the replica's name to its ``Metrics.render()``.
    """
    families: dict[str, Metric] = {}
    for key, text in sorted(texts.items()):
        for family in text_string_to_metric_families(text.decode("utf-8")):
            merged = families.setdefault(family.name, Metric(family.name, family.documentation, family.type, family.unit))
            merged.samples.extend(sample._replace(labels={label: key, **sample.labels}) for sample in family.samples)

    class _Merged:
        def collect(self) -> Iterable[Metric]:
            return list(families.values())

    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Merged())
    return generate_latest(registry)
