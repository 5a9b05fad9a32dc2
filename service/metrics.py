"""Prometheus metrics of one service process (base units, bounded labels, never an MMSI).

Each app owns its own :class:`prometheus_client.CollectorRegistry`, so several apps (tests) never
collide and ``/metrics`` shows exactly this process's series.

With several workers (``vts serve --workers N``) each worker is its own process, so a scrape would
see only the worker that answered it. ``vts serve`` then sets ``PROMETHEUS_MULTIPROC_DIR``
(:data:`MULTIPROC_ENV`) before the workers start: prometheus_client keeps every value in a file
there per process, and :meth:`Metrics.render` sums the counters and histograms of all workers
(gauges: the largest, or for ``vts_model_loaded`` the smallest, over the live workers), so any
worker answers for the whole service. :func:`worker_exited` marks a worker's gauges dead.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Final

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)

#: The environment variable prometheus_client reads for multi-process mode (set by ``vts serve``).
MULTIPROC_ENV: Final = "PROMETHEUS_MULTIPROC_DIR"

#: Buckets (s) for latencies expected in milliseconds: 0.25 ms .. 2.5 s.
MS_BUCKETS_S: Final = (
    0.00025,
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.0075,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
)
#: Buckets (km) for forecast errors: 100 m .. 100 km.
KM_BUCKETS: Final = (0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0)
#: The Content-Type of the exposition format.
CONTENT_TYPE: Final = CONTENT_TYPE_LATEST


class Metrics:
    """The service's counters, histograms and gauges on a registry of their own."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.reports_ingested = Counter(
            "vts_reports_ingested",
            "Position reports received, by result (stored, duplicate, superseded, invalid, "
            "too_old, conflict, jump, course_flip, store_unavailable).",
            ["result"],
            registry=r,
        )
        self.forecast_duration = Histogram(
            "vts_forecast_duration_seconds",
            "Time to compute forecasts (store read, features, rollout), by request kind.",
            ["kind"],
            buckets=MS_BUCKETS_S,
            registry=r,
        )
        self.inference_duration = Histogram(
            "vts_inference_duration_seconds",
            "Time of one batched ONNX Runtime call (one forecast step for all vessels).",
            buckets=MS_BUCKETS_S,
            registry=r,
        )
        self.forecast_batch_size = Histogram(
            "vts_forecast_batch_size",
            "Concurrent single-vessel forecast requests answered together (one store round "
            "trip, one rollout for those not cached).",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=r,
        )
        self.event_loop_lag = Histogram(
            "vts_event_loop_lag_seconds",
            "How late the event loop ran a timer due every 50 ms: how long other work (batched "
            "rollouts, ingest validation, garbage collection) held it when the timer fell due, "
            "so roughly what a request arriving then waits before its turn.",
            buckets=MS_BUCKETS_S,
            registry=r,
        )
        self.forecasts = Counter(
            "vts_forecasts", "Vessel forecasts served, by method.", ["method"], registry=r
        )
        self.forecast_cache_hits = Counter(
            "vts_forecast_cache_hits",
            "Vessel forecasts answered from the forecast cache (window unchanged since computed).",
            registry=r,
        )
        self.forecast_cache_misses = Counter(
            "vts_forecast_cache_misses",
            "Vessel forecasts computed because no current one was cached.",
            registry=r,
        )
        self.vessels_tracked = Gauge(
            "vts_vessels_tracked",
            "Vessels with a window in the store (heard within the TTL).",
            registry=r,
            multiprocess_mode="livemax",  # every worker counts the same shared store
        )
        self.model_loaded = Gauge(
            "vts_model_loaded",
            "1 when the ONNX model is loaded, 0 when serving fallbacks only.",
            registry=r,
            multiprocess_mode="livemin",  # 0 if any live worker serves fallbacks only
        )
        self.store_unavailable = Counter(
            "vts_store_unavailable",
            "Requests answered 503 because the store was down.",
            registry=r,
        )
        self.request_duration = Histogram(
            "vts_http_request_duration_seconds",
            "HTTP request latency by route template and method.",
            ["route", "method"],
            buckets=MS_BUCKETS_S,
            registry=r,
        )
        self.requests = Counter(
            "vts_http_requests",
            "HTTP requests by route template, method and status code.",
            ["route", "method", "status"],
            registry=r,
        )
        # Live verification (service.verification): counted by the replica that scored the
        # point, so the sum over replicas counts each point once.
        self.forecast_error = Histogram(
            "vts_forecast_error_km",
            "Distance from a logged forecast point to the track that came true, by horizon and "
            "method (constant-velocity-reference: constant velocity from the same origin).",
            ["horizon_h", "method"],
            buckets=KM_BUCKETS,
            registry=r,
        )
        self.forecast_scored = Counter(
            "vts_forecast_scored",
            "Served forecast points (those with a radius90_km) verified against the later "
            "track, by horizon and method; the denominator of the coverage.",
            ["horizon_h", "method"],
            registry=r,
        )
        self.forecast_within_radius = Counter(
            "vts_forecast_within_radius",
            "Verified forecast points whose true position fell within radius90_km.",
            ["horizon_h", "method"],
            registry=r,
        )

        self.radius_multiplier = Gauge(
            "vts_radius_multiplier",
            "What the live recalibration (adaptive conformal inference on the verification) "
            "scales the model sidecar's radius90_km by, per horizon; 1 = as calibrated.",
            ["horizon_h"],
            registry=r,
            multiprocess_mode="livemax",  # every worker reads the same database rows
        )

    def keep_only(self, names: Iterable[str]) -> Metrics:
        """Unregister every series but the attributes ``names`` (a process that counts only
        some of them, ``vts verify``, does not serve the others as zeros: an alert on
        ``vts_model_loaded == 0`` would fire on it); returns self."""
        keep = set(names)
        for name, value in vars(self).items():
            if name not in keep and isinstance(value, Counter | Gauge | Histogram):
                self.registry.unregister(value)
        return self

    def render(self) -> bytes:
        """The exposition text of every metric on this registry, or of every worker's where
        several share ``PROMETHEUS_MULTIPROC_DIR`` (the module docstring)."""
        if os.environ.get(MULTIPROC_ENV):
            merged = CollectorRegistry()
            multiprocess.MultiProcessCollector(merged)  # type: ignore[no-untyped-call]
            return bytes(generate_latest(merged))
        return bytes(generate_latest(self.registry))


def worker_exited() -> None:
    """Drop this process's live gauges from the merged view (multi-process mode only)."""
    if os.environ.get(MULTIPROC_ENV):
        multiprocess.mark_process_dead(os.getpid())  # type: ignore[no-untyped-call]
