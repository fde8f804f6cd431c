"""The pipeline's tables as the description gives them (deploy/pipeline.toml, services.runtime.graph):
stages, start order, /metrics ports, which stages scale and which run once per camera.

Read when first needed (not on import: ``pomona --help`` and a test that only imports the launcher read
nothing), once per process (load_pipeline caches it). Functions, not module constants, for that reason.
"""

from __future__ import annotations

from services.runtime.graph import PipelineSpec, load_pipeline


def graph() -> PipelineSpec:
    return load_pipeline()


def services() -> tuple[str, ...]:
    """Start order: consumers first, so the camera's first frame finds live workers."""
    return tuple(reversed(graph().names()))


def source() -> str:
    """The stage without inputs (the camera): started last, by start_camera."""
    return graph().stages[0].name


def metrics_ports() -> dict[str, int]:
    """/metrics port of each stage's worker 0 (the Prometheus targets scrape these)."""
    return {s.name: s.metrics_port for s in graph().stages}


def scalable() -> tuple[str, ...]:
    """The stages whose workers scale (``pomona up --workers``); the others run once per camera."""
    return tuple(s.name for s in graph().stages if s.scalable)


def metrics_port(service: str, worker: int, base_offset: int = 0) -> int:
    return metrics_ports()[service] + 10 * worker + base_offset


def camera_names(n: int) -> tuple[str, ...]:
    """The cameras of ``pomona up --cameras N``: cam0 .. cam{N-1}."""
    return tuple(f"cam{k}" for k in range(n))


def box_of_instance(service: str, instance: str) -> str:
    """The box of ``<service>-<box>-<k>`` ("" for a one-box name ``<service>-<k>`` or another form)."""
    rest = instance[len(service) + 1 :] if instance.startswith(service + "-") else ""
    box, _, k = rest.rpartition("-")
    return box if box and k.isdigit() else ""


def per_camera(service: str) -> bool:
    """A stage that runs once per camera/arm pair (not a shared, scalable worker stage)."""
    return not graph().stage(service).scalable
