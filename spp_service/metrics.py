"""Prometheus metrics of one robot's service, served on a loopback port (docs/recording.md).

:class:`ServiceMetrics` holds the series in a registry of its own (no
module-level state; two services in one process do not mix) and has one
plain method per thing the service shell observes; each is a few
microseconds and takes no lock the tick loop could wait on for long
(prometheus-client's per-metric locks are held for an addition).
:class:`MetricsServer` serves ``GET /metrics`` in the Prometheus text format
from a daemon thread of prometheus-client's own WSGI server, bound to the
loopback only.

Series (every name starts ``spp_``; seconds and bytes in base units)::

    spp_info{robot, cell}                         1
    spp_tick_compute_seconds                      histogram: a tick's work
    spp_tick_jitter_seconds                       histogram: wake-up minus deadline
    spp_tick_overruns_total                       ticks whose work ended after the next deadline
    spp_faults_total{kind}                        faults by kind (impact, restart, strategy, ...)
    spp_mode{spp_mode}                            state set: idle, moving, holding, faulted, ...
    spp_queue_depth                               unfinished jobs on the robot
    spp_intake_busy_total                         requests answered ``busy``
    spp_peer_state_age_seconds{peer}              age of the latest state of each peer
    spp_peer_state_latency_seconds{peer}          histogram: stamp to receipt
    spp_serial_bytes_total                        bytes on the RS-232 line, both ways
    spp_serial_line_share                         histogram: share of the tick period on the line
    spp_line_waypoints_waited_total               waypoints that found the line busy
    spp_line_ticks_held_total                     ticks a moving job held for a waiting waypoint
    spp_line_waypoints_unsent_total               waypoints never sent (a restart point came first)
    spp_estop_events_total{action}                e-stop engaged / released
"""

from __future__ import annotations

import math
import threading
from types import TracebackType
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram, Info
from prometheus_client.exposition import generate_latest, start_http_server

from spp_service.errors import ConfigError

MODES = ("idle", "moving", "holding", "faulted", "estopped")
#: Events (docs/design.md §8) that :meth:`ServiceMetrics.on_event` counts as faults.
FAULT_EVENTS = frozenset(
    {"fault", "strategy_fault", "peer_implausible", "peer_conflict", "certificate_breach"}
)
LOOPBACK = ("127.0.0.1", "::1", "localhost")
DEFAULT_PORT = 9464

_TICK_BUCKETS = (
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.2,
    0.5,
)
_LATENCY_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
_SHARE_BUCKETS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def _nonneg(x: float) -> float:
    return x if math.isfinite(x) and x > 0 else 0.0


class ServiceMetrics:
    """The series of one robot's service (module docstring), in their own registry."""

    def __init__(self, robot: str, cell: str = "") -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        Info("spp", "Which robot and cell this service is.", registry=r).info(
            {"robot": robot, "cell": cell}
        )
        self._compute = Histogram(
            "spp_tick_compute_seconds",
            "Work of one tick (plan, command, publish), s.",
            buckets=_TICK_BUCKETS,
            registry=r,
        )
        self._jitter = Histogram(
            "spp_tick_jitter_seconds",
            "Tick wake-up time minus its deadline, s.",
            buckets=_TICK_BUCKETS,
            registry=r,
        )
        self._overruns = Counter(
            "spp_tick_overruns", "Ticks whose work ended after the next deadline.", registry=r
        )
        self._faults = Counter("spp_faults", "Faults, by kind.", ["kind"], registry=r)
        self._mode = Enum("spp_mode", "The robot's mode.", states=list(MODES), registry=r)
        self._queue = Gauge("spp_queue_depth", "Unfinished jobs on the robot.", registry=r)
        self._busy = Counter("spp_intake_busy", "Requests answered busy.", registry=r)
        self._peer_age = Gauge(
            "spp_peer_state_age_seconds", "Age of a peer's latest state, s.", ["peer"], registry=r
        )
        self._peer_latency = Histogram(
            "spp_peer_state_latency_seconds",
            "A peer state's stamp to its receipt here, s.",
            ["peer"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self._serial_bytes = Counter(
            "spp_serial_bytes", "Bytes on the RS-232 line, both ways.", registry=r
        )
        self._serial_share = Histogram(
            "spp_serial_line_share",
            "Share of a tick period the serial line was busy.",
            buckets=_SHARE_BUCKETS,
            registry=r,
        )
        self._estop = Counter(
            "spp_estop_events", "E-stop engages and releases.", ["action"], registry=r
        )
        for action in ("engaged", "released"):
            self._estop.labels(action=action)  # both series exist from the start
        self._overruns_seen = 0
        self._admission_busy_seen = 0

    def observe_tick(self, compute_s: float, jitter_s: float) -> None:
        """One tick: its work and its wake-up lateness, s (negative or NaN count as 0)."""
        self._compute.observe(_nonneg(compute_s))
        self._jitter.observe(_nonneg(jitter_s))

    def overrun(self) -> None:
        """A tick whose work ended after the next deadline."""
        self._overruns.inc()
        self._overruns_seen += 1

    def sync_overruns(self, total: int) -> None:
        """Bring the overrun counter up to ``total`` (a tick clock's own count); never down."""
        if total > self._overruns_seen:
            self._overruns.inc(total - self._overruns_seen)
            self._overruns_seen = total

    def on_event(self, kind: str, detail: str | None = None) -> None:
        """An event the service puts (docs/design.md §8): faults and e-stops are counted.

        ``fault``, ``strategy_fault``, ``peer_implausible``, ``peer_conflict``
        and ``certificate_breach`` count under ``spp_faults_total{kind}``; ``estop``
        counts as released when ``detail`` is ``released``, else as engaged.
        """
        if kind in FAULT_EVENTS:
            self.fault(kind)
        elif kind == "estop":
            self.estop(detail != "released")

    def fault(self, kind: str) -> None:
        """A fault latched or a task fault, by kind (e.g. ``impact``, ``strategy_fault``)."""
        self._faults.labels(kind=kind).inc()

    def set_mode(self, mode: str) -> None:
        """The robot's mode, one of :data:`MODES`; raises ValueError for another."""
        self._mode.state(mode)

    def set_queue_depth(self, jobs: int) -> None:
        self._queue.set(max(jobs, 0))

    def intake_busy(self) -> None:
        """A request answered ``busy`` (docs/design.md §8)."""
        self._busy.inc()

    def sync_admission_busy(self, total: int) -> None:
        """Bring the busy counter up by the requests Zenoh's thread refused at admission
        (``total`` so far, the bridge's own count; they never reached the loop)."""
        if total > self._admission_busy_seen:
            self._busy.inc(total - self._admission_busy_seen)
            self._admission_busy_seen = total

    def peer_state(self, peer: str, age_s: float, latency_s: float | None = None) -> None:
        """A peer's latest state is ``age_s`` old; ``latency_s``: a new one's stamp to receipt."""
        self._peer_age.labels(peer=peer).set(_nonneg(age_s))
        if latency_s is not None:
            self._peer_latency.labels(peer=peer).observe(_nonneg(latency_s))

    def serial(self, nbytes: int, line_s: float, period_s: float) -> None:
        """What one tick used of the serial line: bytes both ways and seconds of ``period_s``."""
        self._serial_bytes.inc(max(nbytes, 0))
        if period_s > 0:
            self._serial_share.observe(_nonneg(line_s) / period_s)

    def estop(self, engaged: bool) -> None:
        """The e-stop was engaged (``True``) or released."""
        self._estop.labels(action="engaged" if engaged else "released").inc()

    def exposition(self) -> bytes:
        """The current series in the Prometheus text format."""
        return generate_latest(self.registry)


class MetricsServer:
    """``GET /metrics`` of ``metrics`` on ``host:port`` (loopback only; port 0: a free one).

    Raises ConfigError for a host off the loopback or a port that cannot be bound.
    """

    def __init__(
        self, metrics: ServiceMetrics, port: int = DEFAULT_PORT, host: str = "127.0.0.1"
    ) -> None:
        if host not in LOOPBACK:
            raise ConfigError(f"metrics: host must be on the loopback {LOOPBACK}, got {host!r}")
        if not 0 <= port <= 65535:
            raise ConfigError(f"metrics: port must be 0-65535, got {port}")
        try:
            self._server: WSGIServer
            self._thread: threading.Thread
            self._server, self._thread = start_http_server(port, host, metrics.registry)
        except OSError as exc:
            raise ConfigError(f"metrics: cannot listen on {host}:{port}: {exc}") from exc
        self.host = host
        self._closed = False

    @property
    def port(self) -> int:
        return int(self._server.server_port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    def close(self) -> None:
        """Stop serving and release the port (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
