"""Prometheus metrics. Job counts, queue depth, stage durations and upload bytes are read from Redis at
scrape time, so every API replica reports the whole service (workers write stage timings there)."""

from __future__ import annotations

import logging

import redis
from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from jobstore.queue import queue_depth
from jobstore.telemetry import STAGE_BUCKETS

from .state import split_workers

log = logging.getLogger("nficp.api")


class ServiceCollector:
    def __init__(self, state):
        self.state = state

    def collect(self):
        st = self.state
        try:
            counts = st.store.count_by_status()
            depth = queue_depth(st.redis, st.settings)
            stages = st.telemetry.stage_histograms()
            upload = st.telemetry.upload_bytes()
            workers, failed = split_workers(st.telemetry.live_workers())
        except redis.RedisError as e:
            log.warning("metrics: broker unreachable: %s", e)
            up = GaugeMetricFamily("nficp_broker_up", "1 if the broker answered this scrape")
            up.add_metric([], 0)
            yield up
            return
        up = GaugeMetricFamily("nficp_broker_up", "1 if the broker answered this scrape")
        up.add_metric([], 1)
        yield up
        jobs = GaugeMetricFamily("nficp_jobs", "Jobs by status", labels=["status"])
        for s, n in counts.items():
            jobs.add_metric([s], n)
        yield jobs
        q = GaugeMetricFamily("nficp_queue_depth", "Messages waiting in the broker queue")
        q.add_metric([], depth)
        yield q
        w = GaugeMetricFamily("nficp_workers_ready", "Worker processes with the engine loaded")
        w.add_metric([], len(workers))
        yield w
        f = GaugeMetricFamily("nficp_workers_engine_failed", "Worker processes that could not load the engine "
                              "(their worker stopped taking jobs)")
        f.add_metric([], len(failed))
        yield f
        u = CounterMetricFamily("nficp_upload_bytes", "Bytes of accepted uploads")
        u.add_metric([], upload)
        yield u
        h = HistogramMetricFamily("nficp_stage_duration_seconds", "Engine stage durations", labels=["stage"])
        for stage, d in stages.items():
            buckets = [(str(b), d.get(f"le:{b}", 0.0)) for b in STAGE_BUCKETS]
            buckets.append(("+Inf", d.get("count", 0.0)))
            h.add_metric([stage], buckets, sum_value=d.get("sum", 0.0))
        yield h


def build_registry(state) -> tuple[CollectorRegistry, Histogram]:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(state))
    submit = Histogram("nficp_submit_seconds", "Time to accept an upload (this API process)",
                       buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10), registry=registry)
    return registry, submit


def render(app) -> tuple[bytes, str]:
    return generate_latest(app.state.metrics_registry), CONTENT_TYPE_LATEST
