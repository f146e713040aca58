"""The operator gate (xrtk.operator) and the button grammar (xrtk.buttons), with an injected clock."""

import pytest

from xrtk.buttons import Button, ButtonClaim, check_claims
from xrtk.operator import GateSettings, OperatorGate
from xrtk.types import ControllerState, XRFrame

MENU, PRIMARY = Button.parse("left.menu"), Button.parse("left.primary")
B = Button.parse("right.secondary")


class Clock:
    def __init__(self):
        self.ns = 1_000_000_000

    def __call__(self):
        return self.ns


def frame(clock, grip=0.0, **buttons):
    left = ControllerState(grip=grip, **{k[5:]: v for k, v in buttons.items() if k.startswith("left_")})
    right = ControllerState(**{k[6:]: v for k, v in buttons.items() if k.startswith("right_")})
    return XRFrame(left=left, right=right, recv_ns=clock.ns)


def gate(clock, **kw):
    return OperatorGate(GateSettings(estop_button=MENU, rearm_button=PRIMARY, **kw), clock=clock)


def test_button_spelling_round_trips_and_rejects_others():
    assert str(Button.parse("right.axis_click")) == "right.axis_click"
    for bad in ("left_primary", "right.trigger", "", "none", 3):
        with pytest.raises(ValueError, match=r"choose one of: left.primary"):
            Button.parse(bad)


def test_two_owners_of_one_button_are_one_message():
    claims = [
        ButtonClaim(MENU, "safety.estop_button"),
        ButtonClaim(MENU, "recorder.start_stop_button"),
        ButtonClaim(B, "head.recenter_button"),
    ]
    assert check_claims(claims) == [
        (
            "button left.menu is claimed by safety.estop_button and recorder.start_stop_button; "
            "give each its own button (or null)"
        )
    ]


def test_waiting_before_the_first_frame_is_not_a_watchdog_hold():
    clock = Clock()
    g = gate(clock)
    assert [g.step(None).reason for _ in range(3)] == ["waiting"] * 3
    ti = g.step(frame(clock))
    assert ti.reason == "ok" and ti.frame is not None and not ti.reset
    assert g.report()["watchdog_holds"] == 0 and g.report()["waiting_ticks"] == 3


def test_stale_frame_holds_once_per_loss_and_resets_modes_once():
    clock = Clock()
    g = gate(clock, max_xr_age_s=0.1)
    f = frame(clock)
    assert g.step(f).reason == "ok"
    clock.ns += 150_000_000  # the same frame, 150 ms later
    first, second = g.step(f), g.step(f)
    assert (first.reason, first.frame, first.reset) == ("stale", None, True)
    assert (second.reason, second.reset) == ("stale", False)
    assert first.newest is f and first.age_s == pytest.approx(0.15)
    assert g.step(None).reason == "stale"  # the source lost its headset: still the same loss
    assert g.report()["watchdog_holds"] == 1
    assert g.step(frame(clock)).reason == "ok"
    clock.ns += 200_000_000
    g.step(None)
    assert g.report()["watchdog_holds"] == 2


def test_button_edges_and_no_release_on_a_link_drop():
    clock = Clock()
    g = OperatorGate(GateSettings(), clock=clock)
    assert g.step(frame(clock, right_secondary=True)).pressed == {B}
    assert g.step(frame(clock, right_secondary=True)).pressed == frozenset()
    clock.ns += 1_000_000_000
    stale = g.step(None)
    assert stale.released == frozenset() and stale.pressed == frozenset()
    back = g.step(frame(clock, right_secondary=True))
    assert back.pressed == frozenset()  # still held from before the drop: no second press
    assert g.step(frame(clock)).released == {B}


def test_a_new_operator_holding_a_button_is_no_press_and_letting_go_no_release():
    clock = Clock()
    g = OperatorGate(GateSettings(), clock=clock)
    g.step(frame(clock, right_secondary=True))
    g.forget_buttons()  # SIGUSR1 released the headset: the next one's buttons start where they are
    ti = g.step(frame(clock, left_primary=True))
    assert ti.pressed == frozenset() and ti.released == frozenset()
    assert g.step(frame(clock)).released == {PRIMARY}


def test_fresh_is_the_steps_rule_and_counts_nothing():
    clock = Clock()
    g = gate(clock, max_xr_age_s=0.1)
    f = frame(clock)
    assert g.fresh(f) and not g.fresh(None) and not g.seen_frame
    clock.ns += 100_000_001
    assert not g.fresh(f) and g.report()["waiting_ticks"] == 0


def test_estop_latches_and_rearms_only_after_release_with_grips_open():
    clock = Clock()
    g = gate(clock)
    ti = g.step(frame(clock, left_menu=True))
    assert (ti.reason, ti.frame, ti.estopped) == ("estop", None, True)
    assert g.step(frame(clock, left_menu=True, left_primary=True)).reason == "estop"  # e-stop still held
    assert g.step(frame(clock)).reason == "estop"  # released, no re-arm yet
    assert g.step(frame(clock, grip=0.9, left_primary=True)).reason == "estop"  # grip closed
    g.step(frame(clock))
    ti = g.step(frame(clock, left_primary=True))
    assert ti.reason == "ok" and ti.frame is not None
    assert g.report()["estops"] == 1 and not g.report()["estopped"]


def test_buttons_still_produce_events_while_estopped():
    clock = Clock()
    g = gate(clock)
    g.step(frame(clock, left_menu=True))
    ti = g.step(frame(clock, right_secondary=True))
    assert ti.estopped and ti.pressed == {B} and ti.newest is not None


def test_disabled_safety_has_no_watchdog_and_no_estop():
    clock = Clock()
    g = OperatorGate(GateSettings(enabled=False, estop_button=MENU), clock=clock)
    f = frame(clock, left_menu=True)
    clock.ns += 10_000_000_000
    assert g.step(f).reason == "ok"


def test_a_button_field_is_validated_with_its_location_and_written_as_spelled():
    from dataclasses import dataclass

    from xrtk.errors import ConfigError
    from xrtk.settings import from_dict, setting, yaml_value

    @dataclass
    class S:
        stop: Button | None = setting(Button.parse("left.menu"), "stops")
        rate: float = setting(1.0, "a rate", min=0.0)
        names: list[str] = setting([], "names")

    assert from_dict(S, {"stop": "right.primary"}).stop == Button("right", "primary")
    assert from_dict(S, {"stop": None}).stop is None
    assert yaml_value(S().stop) == "left.menu"
    a, b = S(), S()
    a.names.append("x")
    assert b.names == []  # a mutable default is copied per instance
    with pytest.raises(ConfigError, match=r"stop: 'none' is not a button; choose one of: left.primary"):
        from_dict(S, {"stop": "none"})
    with pytest.raises(ConfigError, match=r"rate: must be >= 0.0"):
        from_dict(S, {"rate": -1})
