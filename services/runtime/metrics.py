"""Every Prometheus metric of Pomona, named once.

Names are ``pomona_<what>_<unit>``; labels are low-cardinality only (service, instance, stage, reason,
outcome). Each service instance owns an isolated ``CollectorRegistry`` so tests can read exact values.
Dashboards (``deploy/grafana``) and alert rules (``deploy/prometheus``) use these names.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

# The paper's figure on a GTX-980M laptop: our real-time budget per frame, capture to pose.
BUDGET_S = 0.32

STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.06, 0.08, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.5)
E2E_BUCKETS_S = (
    0.05,
    0.08,
    0.1,
    0.12,
    0.14,
    0.16,
    0.2,
    0.24,
    0.28,
    0.32,
    0.36,
    0.4,
    0.5,
    0.75,
    1.0,
    2.0,
    5.0,
)

# Metric names, for code that reads them back (tests, dashboards' generator, bench).
MESSAGES_IN = "pomona_messages_in_total"
MESSAGES_OUT = "pomona_messages_out_total"
FRAMES_DROPPED = "pomona_frames_dropped_total"
BAD_MESSAGES = "pomona_bad_messages_total"
FRUITS_REJECTED = "pomona_fruits_rejected_total"
PROCESSING_SECONDS = "pomona_processing_seconds"
IN_PROGRESS = "pomona_in_progress"
LAST_PROCESSED = "pomona_last_processed_timestamp_seconds"
SERVICE_INFO = "pomona_service_info"
E2E_LATENCY = "pomona_e2e_latency_seconds"
STAGE_LATENCY = "pomona_stage_latency_seconds"
FRAMES_OVER_BUDGET = "pomona_frames_over_budget_total"
FRAMES_ACCOUNTED = "pomona_frames_accounted_total"
POSES_REJECTED = "pomona_poses_rejected_total"
ARM_PICKS = "pomona_arm_picks_total"
LIVE_INSTANCES = "pomona_live_instances"
FRUITS_COUNTED = "pomona_fruits_counted_total"
BUDGET_GAUGE = "pomona_latency_budget_seconds"
BUS_RECEIVED_BYTES = "pomona_bus_received_bytes_total"
CAMERA_SOURCE_SECONDS = "pomona_camera_source_seconds"
LINK_ENCODE_SECONDS = "pomona_link_encode_seconds"  # compressing a frame for another box (camera)
LINK_DECODE_SECONDS = "pomona_link_decode_seconds"  # decompressing it (recognition)
RESTARTS = "pomona_restarts_total"
CLOCK_SKEW = "pomona_clock_skew_seconds"
# The ROS 2 bridge (services/ros2_bridge): messages and CDR bytes it put on rmw_zenoh keys, by ROS topic,
# and Pomona content it could not express (a grasp without a base pose, ...), by reason.
ROS2_PUBLISHED = "pomona_ros2_published_total"
ROS2_PUBLISHED_BYTES = "pomona_ros2_published_bytes_total"
ROS2_SKIPPED = "pomona_ros2_skipped_total"

# Label values that come from the network (a FrameDropped's stage and reason, a trail's stage names, a
# liveliness key's service, an arm status's reason) are taken only from these fixed sets; anything else
# is the label OTHER, so a publisher inventing names cannot add series (issue 30).
OTHER = "other"


def stage_labels() -> frozenset[str]:
    """The stage label values: the stages and observers of the pipeline description (deploy/pipeline.toml,
    the one place stage names are spelled), the monitor, and ``bus`` (the timing trail's transit)."""
    from services.runtime.graph import PipelineFileError, load_pipeline

    try:
        return _stage_labels(load_pipeline())  # both cached: a dict look-up per call
    except PipelineFileError:  # the services refuse to start then; a tool still labels safely
        return frozenset({"bus", "monitor"})


@functools.cache
def _stage_labels(spec) -> frozenset[str]:
    return frozenset({*spec.names(), *(o.name for o in spec.observers), "monitor", "bus"})


# FrameDropped.reason values the stages send (Service.report_drop callers; a test keeps this complete).
DROP_REASONS = frozenset(
    {"stale", "no_worker", "error", "no_fruit", "no_depth", "no_valid_cloud", "bad_image"}
)
# ArmStatus.reason values become part of pomona_arm_picks_total{result}: the first few distinct valid
# names are kept as they are, the rest are OTHER (arm drivers name their own failures).
MAX_ARM_REASONS = 16

# pomona_bad_messages_total reasons for what the bounds refuse (services/runtime/bounds.py).
BAD_INPUT = "bad_input"  # header names not [A-Za-z0-9_-]{1,64}, or not the key's own
TOO_MANY_CAMERAS = "too_many_cameras"  # a camera name past bounds.MAX_CAMERAS in use at once
# A compressed frame whose JPEG or zstd is not what its intrinsics say (image_transport); also its drop.
BAD_IMAGE = "bad_image"
TOO_MANY_TOKENS = "too_many_tokens"  # a liveliness token past bounds.MAX_LIVE_TOKENS
FRAME_ID_JUMP = "frame_id_jump"  # an id implausibly far above its camera life's (ledgers, recorder)
UNCONFIRMED_LIFE = "unconfirmed_life"  # an outcome for a camera life its camera never confirmed, refused
# A FrameDropped for a frame whose GraspPoses came after it (forged, or a stage's bug): the poses decide.
EARLY_DROP = "early_drop"
TOO_MANY_GAPS = "too_many_gaps"  # a FramesSkipped past a camera life's bound of announced gaps


def label(value: str, allowed: frozenset[str]) -> str:
    """``value`` when it is one of ``allowed``, else :data:`OTHER`: the one way a network value becomes a
    Prometheus label value."""
    return value if value in allowed else OTHER


@dataclass
class ServiceMetrics:
    """The per-stage metrics every service has. Create with :func:`service_metrics`."""

    registry: CollectorRegistry
    service: str
    instance: str
    messages_in: Counter
    messages_out: Counter
    dropped: Counter
    bad_messages: Counter
    fruits_rejected: Counter
    processing: Histogram
    in_progress: Gauge
    last_processed: Gauge
    bus_received: Counter

    def labels(self) -> dict[str, str]:
        return {"service": self.service, "instance": self.instance}

    def drop(self, reason: str, n: int = 1) -> None:
        self.dropped.labels(self.service, self.instance, reason).inc(n)

    def bad(self, reason: str) -> None:
        self.bad_messages.labels(self.service, self.instance, reason).inc()

    def reject_fruit(self, reason: str) -> None:
        self.fruits_rejected.labels(self.service, self.instance, reason).inc()

    def count_in(self) -> None:
        self.messages_in.labels(self.service, self.instance).inc()

    def count_out(self) -> None:
        self.messages_out.labels(self.service, self.instance).inc()

    def observe_processing(self, seconds: float) -> None:
        self.processing.labels(self.service, self.instance).observe(seconds)
        self.last_processed.labels(self.service, self.instance).set(time.time())


def service_metrics(service: str, instance: str, registry: CollectorRegistry | None = None) -> ServiceMetrics:
    reg = registry or CollectorRegistry()
    sl = ("service", "instance")
    info = Gauge(SERVICE_INFO, "Always 1 for a running service instance", sl, registry=reg)
    info.labels(service, instance).set(1)
    Gauge(BUDGET_GAUGE, "The real-time budget per frame, capture to pose", registry=reg).set(BUDGET_S)
    m = ServiceMetrics(
        registry=reg,
        service=service,
        instance=instance,
        messages_in=Counter(MESSAGES_IN.removesuffix("_total"), "Messages received", sl, registry=reg),
        messages_out=Counter(MESSAGES_OUT.removesuffix("_total"), "Messages published", sl, registry=reg),
        dropped=Counter(
            FRAMES_DROPPED.removesuffix("_total"),
            "Frames this stage gave up on, by reason",
            (*sl, "reason"),
            registry=reg,
        ),
        bad_messages=Counter(
            BAD_MESSAGES.removesuffix("_total"),
            "Undecodable or invalid messages, by reason",
            (*sl, "reason"),
            registry=reg,
        ),
        fruits_rejected=Counter(
            FRUITS_REJECTED.removesuffix("_total"),
            "Detected fruits that gave no usable cloud or grasp, by reason",
            (*sl, "reason"),
            registry=reg,
        ),
        processing=Histogram(
            PROCESSING_SECONDS, "Time to process one message", sl, buckets=STAGE_BUCKETS_S, registry=reg
        ),
        in_progress=Gauge(IN_PROGRESS, "Messages being processed now", sl, registry=reg),
        last_processed=Gauge(LAST_PROCESSED, "Unix time of the last processed message", sl, registry=reg),
        bus_received=Counter(
            BUS_RECEIVED_BYTES.removesuffix("_total"),
            "Payload bytes this instance received from the bus, by topic",
            (*sl, "topic"),
            registry=reg,
        ),
    )
    m.messages_in.labels(service, instance)
    m.messages_out.labels(service, instance)
    m.in_progress.labels(service, instance).set(0)
    return m


@dataclass
class PipelineMetrics:
    """End-to-end metrics, kept by the pose consumer (the end of the line)."""

    e2e: Histogram
    stage: Histogram
    over_budget: Counter
    accounted: Counter
    poses_rejected: Counter
    arm_picks: Counter
    live_instances: Gauge
    fruits_counted: Counter
    clock_skew: Gauge


def pipeline_metrics(registry: CollectorRegistry) -> PipelineMetrics:
    return PipelineMetrics(
        e2e=Histogram(
            E2E_LATENCY, "Capture-to-pose latency per frame", buckets=E2E_BUCKETS_S, registry=registry
        ),
        stage=Histogram(
            STAGE_LATENCY,
            "Per-stage latency from the timing trail (receive to publish, or transit)",
            ("stage",),
            buckets=STAGE_BUCKETS_S,
            registry=registry,
        ),
        over_budget=Counter(
            FRAMES_OVER_BUDGET.removesuffix("_total"),
            f"Frames whose capture-to-pose latency exceeded {BUDGET_S} s",
            registry=registry,
        ),
        accounted=Counter(
            FRAMES_ACCOUNTED.removesuffix("_total"),
            "Every camera frame's fate: processed, dropped (by stage, reason) or lost",
            ("outcome", "stage", "reason"),
            registry=registry,
        ),
        poses_rejected=Counter(
            POSES_REJECTED.removesuffix("_total"),
            "Grasp poses the arm side refused, by reason",
            ("reason",),
            registry=registry,
        ),
        arm_picks=Counter(
            ARM_PICKS.removesuffix("_total"),
            "Picks the arm finished, by result",
            ("result",),
            registry=registry,
        ),
        live_instances=Gauge(
            LIVE_INSTANCES, "Live service instances seen on the bus", ("stage",), registry=registry
        ),
        fruits_counted=Counter(
            FRUITS_COUNTED.removesuffix("_total"),
            "Distinct fruits the tracker has counted (the yield estimate)",
            registry=registry,
        ),
        clock_skew=Gauge(
            CLOCK_SKEW,
            "How far the newest frame's capture stamp lies ahead of this host's clock (0: not ahead); "
            "a camera box's clock ahead of the arm box's",
            registry=registry,
        ),
    )


def restarts_counter(registry: CollectorRegistry) -> Counter:
    """Restarts of each child by ``pomona up``'s supervisor (services/launcher/supervisor.py)."""
    return Counter(
        RESTARTS.removesuffix("_total"),
        "Times the launcher restarted a service instance or the router after it exited",
        ("service", "instance"),
        registry=registry,
    )


def ros2_bridge_counters(registry: CollectorRegistry) -> tuple[Counter, Counter, Counter]:
    """(published{ros_topic}, published bytes{ros_topic}, skipped{reason}) of the ROS 2 bridge."""
    sl = ("service", "instance")
    return (
        Counter(
            ROS2_PUBLISHED.removesuffix("_total"),
            "ROS 2 messages put on rmw_zenoh keys",
            (*sl, "ros_topic"),
            registry=registry,
        ),
        Counter(
            ROS2_PUBLISHED_BYTES.removesuffix("_total"),
            "CDR payload bytes put on rmw_zenoh keys",
            (*sl, "ros_topic"),
            registry=registry,
        ),
        Counter(
            ROS2_SKIPPED.removesuffix("_total"),
            "Pomona content the bridge could not express in ROS 2, by reason",
            (*sl, "reason"),
            registry=registry,
        ),
    )
