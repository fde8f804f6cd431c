"""Exit codes as a supervisor acts on them: 2 only for a service that cannot start, 1 for a runtime
failure (restarted by ``pomona up`` and by systemd, whose units keep ``RestartPreventExitStatus=2``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.runtime.bus import FakeBus
from services.runtime.config import CommonConfig, MetricsConfig
from services.runtime.entry import EXIT_CANNOT_START, EXIT_RUNTIME_ERROR, service_main
from services.runtime.service import Service


@dataclass
class _Cfg:
    common: CommonConfig = field(default_factory=lambda: CommonConfig(metrics=MetricsConfig(port=0)))
    fail_in: str = "step"  # setup | step | never


class _Flaky(Service):
    """Fails where its config says, with the ValueError a source or decoder raises."""

    name = "flaky"

    def __init__(self, cfg: _Cfg) -> None:
        super().__init__(cfg.common, FakeBus())
        self.cfg = cfg

    def setup(self) -> None:
        if self.cfg.fail_in == "setup":
            raise ValueError("the model's metadata does not match")

    def step(self) -> None:
        if self.cfg.fail_in == "step":
            raise ValueError("the camera stream broke")
        self.stop()


def test_a_runtime_value_error_exits_1_so_it_is_restarted():
    assert service_main(_Flaky, _Cfg, ["--set", "fail_in=step"]) == EXIT_RUNTIME_ERROR == 1


def test_a_start_up_error_exits_2_and_is_not_restarted():
    assert service_main(_Flaky, _Cfg, ["--set", "fail_in=setup"]) == EXIT_CANNOT_START == 2


def test_a_config_error_exits_2():
    assert service_main(_Flaky, _Cfg, ["--set", "no_such_field=1"]) == 2


def test_a_clean_stop_exits_0():
    assert service_main(_Flaky, _Cfg, ["--set", "fail_in=never"]) == 0


def test_process_wide_allocator_settings_are_made_at_process_start_not_by_opening_a_bus():
    """glibc's mallopt changes the whole process: it belongs to a process's start (service_main), not to
    ZenohBus, which tools and tests open too (issue 24)."""
    import inspect

    from services.runtime import bus, entry

    assert "keep_big_buffers" not in inspect.getsource(bus.ZenohBus)
    assert "keep_big_buffers()" in inspect.getsource(entry.service_main)


def test_an_identity_name_that_is_no_key_chunk_exits_2(capsys, caplog):
    """Robot and camera names are key chunks and what every header says: [A-Za-z0-9_-]{1,64} (issue 30)."""
    argv = ["--set", "fail_in=never", "--set", 'common.identity.camera="cam/0"']
    assert service_main(_Flaky, _Cfg, argv) == EXIT_CANNOT_START
    assert "common.identity.camera 'cam/0': expected [A-Za-z0-9_-]{1,64}" in caplog.text
