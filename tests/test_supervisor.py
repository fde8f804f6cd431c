"""The launcher's supervisor on fake processes: backoff, budget, router always restarted, config errors."""

import signal

from services.launcher.supervisor import RestartPolicy, Supervisor


class FakeProc:
    def __init__(self) -> None:
        self.code = None

    def poll(self):
        return self.code


def make(policy: RestartPolicy):
    lines, counted, started = [], [], []

    def start():
        p = FakeProc()
        started.append(p)
        return p

    sup = Supervisor(policy, lines.append, counted.append)
    return sup, lines, counted, started, start


def test_a_failed_service_is_restarted_with_doubling_backoff_and_counted():
    sup, lines, counted, started, start = make(RestartPolicy(backoff_initial_s=1.0, backoff_max_s=3.0))
    first = FakeProc()
    sup.add("recognition-0", first, start)
    first.code = -signal.SIGKILL
    sup.poll(now=100.0)
    assert "recognition-0 killed by SIGKILL; restarting in 1.0 s" in lines
    sup.poll(now=100.5)
    assert not started  # still backing off
    sup.poll(now=101.0)
    assert len(started) == 1 and counted == ["recognition-0"]
    delays = []
    for t in (102.0, 110.0, 120.0):
        started[-1].code = 1
        sup.poll(now=t)
        delays.append(sup.children["recognition-0"].restart_at - t)
        sup.poll(now=t + 5.0)
    assert delays == [2.0, 3.0, 3.0]  # doubled, capped at backoff_max_s
    assert sup.restarts() == {"recognition-0": 4}


def test_restart_budget_gives_up():
    sup, lines, _, started, start = make(RestartPolicy(max_restarts=2, window_s=60.0, backoff_initial_s=0.1))
    p = FakeProc()
    sup.add("grasp_estimation-0", p, start)
    t = 0.0
    for _ in range(3):
        (started[-1] if started else p).code = 1
        sup.poll(now=t)
        sup.poll(now=t + 1.0)
        t += 2.0
    assert [c.name for c in sup.given_up()] == ["grasp_estimation-0"]
    assert any("giving up: 2 restarts within 60 s" in line for line in lines)


def test_never_mode_clean_exit_and_config_errors_are_not_restarted():
    for policy, code, why in (
        (RestartPolicy(mode="never"), 1, "--restart never"),
        (RestartPolicy(), 0, "it stopped cleanly"),
        (RestartPolicy(), 2, "a configuration error"),
    ):
        sup, lines, _, started, start = make(policy)
        p = FakeProc()
        sup.add("pose_consumer-0", p, start)
        p.code = code
        sup.poll(now=0.0)
        sup.poll(now=100.0)
        assert not started and sup.given_up(), (policy, code)
        assert why in lines[0]


def test_the_router_is_restarted_on_any_exit_after_a_short_delay():
    sup, lines, _, started, start = make(RestartPolicy(mode="never", router_delay_s=0.3))
    p = FakeProc()
    sup.add("router", p, start, always=True)
    p.code = 0
    sup.poll(now=0.0)
    assert lines == ["router exited with code 0; restarting in 0.3 s"]
    sup.poll(now=0.3)
    assert len(started) == 1 and sup.restarts() == {"router": 1}
