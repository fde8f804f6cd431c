"""The arm's safety state machine (services/arm_controller/safety.py), alone: Hypothesis drives it with
sequences of commands, heartbeats on every kind of key, safe-point ticks, pick ends, re-arms and
recoveries, with time passing in between, and checks what must hold after every event."""

from __future__ import annotations

from hypothesis import find, given, settings
from hypothesis import strategies as st

from proto.v1 import keys
from services.arm_controller.safety import DISARMING_REASONS, ArmSafety, Source, State, heartbeat_source

DEADMAN_S = 1.0

events = st.one_of(
    # Two commander lives (epochs 1 and 2): the other life's heartbeats during a pick are refused.
    st.tuples(st.just("command"), st.sampled_from([1, 2])),
    st.tuples(st.just("heartbeat"), st.sampled_from(list(Source)), st.booleans(), st.sampled_from([1, 2])),
    st.tuples(st.just("tick")),
    st.tuples(
        st.just("done"),
        st.sampled_from(["", "detach_failed", "unreachable", "stopped", *sorted(DISARMING_REASONS)]),
    ),
    st.tuples(st.just("recovered"), st.booleans()),
)
steps = st.lists(st.tuples(events, st.floats(0.0, 1.6)), max_size=60)


@settings(max_examples=400, deadline=None)
@given(steps)
def test_the_safety_properties_hold_over_any_sequence(seq):
    check_sequence(seq)


def test_the_property_reaches_the_branches_it_claims():
    """The strategy does generate each case the property checks (issue 41: it once never sent a wrong
    epoch); ``find`` fails when no sequence reaches one."""
    for branch in ("wrong_epoch", "deadman", "recover", "rearm_not_operator", "busy", "disarmed"):
        find(steps, lambda seq, b=branch: b in check_sequence(seq), settings=settings(max_examples=2000))


def check_sequence(seq) -> set[str]:
    """Run one sequence against the model, asserting every property; returns the branches it reached."""
    reached: set[str] = set()
    commander = 0
    now = 0.0
    s = ArmSafety(DEADMAN_S, now)
    heard = now  # the last command or plain heartbeat without rearm: what the deadman may count
    must_rearm = False  # a stop happened and no operator re-arm + recovery has followed since
    recover_out = False  # a ``recover`` decision answered an operator re-arm and was not reported yet
    picking = False
    plain_rearms = 0
    for (event, *args), dt in seq:
        now += dt
        before = s.state
        if event == "command":
            (epoch,) = args
            d = s.on_command(now, epoch)
            if not picking or epoch == commander:
                heard = now  # proof of life of its own commander's pick only
            if d.action == "start":
                assert before is State.IDLE and not picking, "a pick started while busy or disarmed"
                assert not must_rearm, "a pick started after a stop without a re-arm"
                picking, commander = True, epoch
            else:
                assert d.action == "reject"
                assert d.reason == ("disarmed" if before is State.DISARMED else "busy")
                assert before is State.DISARMED or picking
                reached.add(d.reason)
        elif event == "heartbeat":
            source, rearm, epoch = args
            d = s.on_heartbeat(source, rearm, now, epoch)
            assert d.action in ("none", "refuse", "recover")
            if d.action == "recover":
                assert source is Source.REARM and rearm, "re-armed by something else than the operator"
                assert before is State.DISARMED and not picking
                recover_out = True
                reached.add("recover")
            if source is Source.HEARTBEAT and rearm:
                plain_rearms += 1
                assert (d.action, d.reason) == ("refuse", "rearm_not_operator")
                reached.add("rearm_not_operator")
            if source is Source.HEARTBEAT and not rearm:
                if picking and epoch != commander:
                    assert (d.action, d.reason) == ("refuse", "wrong_epoch"), "another life kept it alive"
                    reached.add("wrong_epoch")
                else:
                    heard = now
            if source is not Source.HEARTBEAT:
                assert s.last_heard_s == heard, "the re-arm key kept the deadman quiet"
        elif event == "tick":
            d = s.on_tick(now)
            if picking and before is State.EXECUTING and now - heard > DEADMAN_S:
                assert (d.action, d.reason) == ("stop", "deadman")
                reached.add("deadman")
            elif picking and before is State.DISARMED:
                assert d.action == "stop", "a disarmed arm was let go on"
            else:
                assert d.action == "none"
            if d.action == "stop":
                must_rearm = True
        elif event == "done":
            (reason,) = args
            s.on_pick_done(reason)
            if picking and (reason in DISARMING_REASONS or before is State.DISARMED):
                must_rearm = True
            picking = False
        elif event == "recovered":
            (ok,) = args
            d = s.on_recovered(ok, now)
            if ok and recover_out:
                must_rearm = False
                assert s.state is State.IDLE
                heard = now
            else:
                assert s.state is before, "a recovery nobody asked for (or one that failed) re-armed"
            recover_out = False
        # Invariants after every event.
        assert s.picking == picking
        assert (s.state is State.EXECUTING) <= picking
        assert (s.state is State.DISARMED) == must_rearm
        assert s.counts["rearm_not_operator"] == plain_rearms
    return reached


def test_a_disarm_leaves_nothing_to_run_later():
    """The bug of the one-place queue, at the core: a command during a pick is rejected (not kept), the
    deadman disarms, heartbeats come back -- and nothing starts until the operator re-arms."""
    s = ArmSafety(DEADMAN_S, 0.0)
    assert s.on_command(0.0).action == "start"
    assert (s.on_command(0.1).action, s.on_command(0.1).reason) == ("reject", "busy")
    assert s.on_tick(0.5).action == "none"
    assert s.on_tick(1.2).reason == "deadman"
    s.on_pick_done("deadman")
    s.on_heartbeat(Source.HEARTBEAT, False, 1.5)
    assert s.state is State.DISARMED
    assert s.on_heartbeat(Source.HEARTBEAT, True, 1.6).reason == "rearm_not_operator"
    assert s.on_command(1.7).reason == "disarmed"
    assert s.on_heartbeat(Source.REARM, True, 2.0).action == "recover"
    s.on_recovered(True, 2.1)
    assert s.state is State.IDLE and s.on_command(2.2).action == "start"
    assert s.counts == {"busy": 2, "deadman": 1, "rearm_not_operator": 1, "disarmed": 1}


def test_heartbeat_keys_are_classified_exactly():
    robot = "harvester1"
    assert heartbeat_source(keys.ARM_HEARTBEAT.key(robot, "cam0"), robot) is Source.HEARTBEAT
    assert heartbeat_source(keys.rearm_key(robot, "cam0"), robot) is Source.REARM
    for key in (
        keys.rearm_key("other-robot", "cam0"),
        keys.ARM_HEARTBEAT.key(robot, "*"),
        keys.ARM_HEARTBEAT.key(robot, "cam0") + "/*",
        keys.ARM_HEARTBEAT.key(robot, "cam0") + "/**",
        keys.rearm_key(robot, "cam0") + "/x",
        keys.ARM_HEARTBEAT.key(robot, "cam0") + "/to/arm",
        "pomona",
    ):
        assert heartbeat_source(key, robot) is Source.OTHER, key
