from __future__ import annotations

import logging
import queue
import threading
import time

from proto import codec
from proto.v1 import keys
from proto.v1 import messages as m
from services.arm_controller.arm import ArmController, make_arm
from services.arm_controller.config import ArmControllerConfig
from services.runtime.bus import Bus
from services.runtime.service import Service

log = logging.getLogger(__name__)


class ArmControllerService(Service):
    """Runs one pick at a time; a command that arrives while the arm is busy is rejected (``busy``)."""

    name = "arm_controller"

    def __init__(
        self, cfg: ArmControllerConfig, bus: Bus | None = None, arm: ArmController | None = None
    ) -> None:
        super().__init__(cfg.common, bus)
        self.cfg = cfg
        self.arm = arm
        self._commands: queue.Queue[m.ArmCommand] = queue.Queue(maxsize=1)
        self._last_heard = time.monotonic()  # a valid command or heartbeat from the pose consumer
        self.disarmed = threading.Event()  # set by a deadman stop; cleared by an explicit re-arm

    def setup(self) -> None:
        if self.arm is None:
            self.arm = make_arm(self.cfg.arm, self.cfg.sim, self.cfg.ur)
        self.subscribe(keys.ARM_COMMAND, keys.ARM_COMMAND.any_key(self.robot, "*"), self._on_command)
        self.subscribe(
            keys.ARM_HEARTBEAT,
            keys.ARM_HEARTBEAT.any_key(self.robot, "*"),
            self._on_heartbeat,
            count_in=False,
        )
        if hasattr(self.arm, "observe_truth"):  # the simulated arm judges picks against the synthetic world
            self.subscribe(
                keys.SIM_TRUTH, keys.SIM_TRUTH.any_key(self.robot, "*"), self._on_truth, count_in=False
            )

    def _on_truth(self, truth: m.SimTruth, key: str, recv_ns: int) -> None:
        self.arm.observe_truth(truth.apples)

    def _status(self, cmd: m.ArmCommand, state: str, reason: str = "", duration_s: float = 0.0) -> None:
        status = m.ArmStatus(
            header=m.make_header(
                m.ArmStatus.SCHEMA, cmd.header.robot, cmd.header.camera, cmd.header.frame_id, time.time_ns()
            ),
            command_id=cmd.command_id,
            state=state,
            reason=reason,
            duration_s=duration_s,
        )
        self.bus.put(
            keys.ARM_STATUS, keys.ARM_STATUS.key(cmd.header.robot, cmd.header.camera), codec.encode(status)
        )
        self.metrics.count_out()

    def _on_heartbeat(self, hb: m.ArmHeartbeat, key: str, recv_ns: int) -> None:
        if key != keys.rearm_key(hb.header.robot, hb.header.camera):
            self._last_heard = time.monotonic()  # the operator's re-arm key is no deadman heartbeat
        if hb.rearm and self.disarmed.is_set():
            self.disarmed.clear()
            log.warning("re-armed by %s", hb.sender)

    def should_stop(self) -> str | None:
        """Asked by the arm at every safe point of a pick (services.arm_controller.arm.ShouldStop)."""
        if self.stop_event.is_set():
            return "stopped"
        if self.cfg.deadman_s and time.monotonic() - self._last_heard > self.cfg.deadman_s:
            if not self.disarmed.is_set():
                self.disarmed.set()
                self.metrics.drop("deadman")
                log.error(
                    "deadman: nothing from the pose consumer for %.1f s while moving: arm stopped and "
                    "disarmed until `pomona arm rearm`",
                    time.monotonic() - self._last_heard,
                )
            return "deadman"
        return None

    def _on_command(self, cmd: m.ArmCommand, key: str, recv_ns: int) -> None:
        self._last_heard = time.monotonic()
        if self.disarmed.is_set():
            self.metrics.drop("disarmed")
            self._status(cmd, "rejected", "disarmed")
            return
        try:
            self._commands.put_nowait(cmd)
        except queue.Full:
            self.metrics.drop("busy")
            self._status(cmd, "rejected", "busy")
            return
        self._status(cmd, "accepted")

    def step(self) -> None:
        try:
            cmd = self._commands.get(timeout=0.1)
        except queue.Empty:
            return
        self.metrics.in_progress.labels(self.name, self.instance).inc()
        t0 = time.perf_counter()
        try:
            self._status(cmd, "executing")
            result = self.arm.pick(cmd.T_base_grasp, cmd.radius_m, self.should_stop)
            self._status(cmd, "succeeded" if result.success else "failed", result.reason, result.duration_s)
        except Exception as exc:  # the driver failed: report it, keep serving
            log.exception("pick %d failed", cmd.command_id)
            self._status(cmd, "failed", type(exc).__name__)
        finally:
            self.metrics.in_progress.labels(self.name, self.instance).dec()
            self.metrics.observe_processing(time.perf_counter() - t0)

    def teardown(self) -> None:
        if self.arm is not None:
            self.arm.close()
