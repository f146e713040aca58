"""The operator gate's e-stop / re-arm requests (what the console's buttons call from their thread)."""

from __future__ import annotations

from test_operator_gate import Clock, frame, gate


def test_a_requested_estop_latches_at_the_next_step_and_counts():
    clock = Clock()
    g = gate(clock)
    assert g.step(frame(clock)).reason == "ok"
    g.request_estop()
    assert not g.estopped  # nothing happens off the loop thread
    ti = g.step(frame(clock))
    assert ti.reason == "estop" and ti.reset and g.estopped
    assert g.report()["estops"] == 1
    g.request_estop()  # latched already: not counted again
    assert g.step(frame(clock)).reason == "estop"
    assert g.report()["estops"] == 1


def test_a_requested_estop_latches_also_without_a_fresh_frame():
    clock = Clock()
    g = gate(clock)
    g.request_estop()
    assert g.step(None).reason == "waiting"
    assert g.estopped
    clock.ns += 10**9
    assert g.step(frame(clock)).reason == "estop"


def test_a_requested_rearm_releases_unless_the_estop_button_is_held():
    clock = Clock()
    g = gate(clock)
    g.step(frame(clock, left_menu=True))  # the headset's e-stop button latches
    assert g.estopped
    g.request_rearm()
    assert g.step(frame(clock, left_menu=True)).reason == "estop"  # still held: stays latched
    g.step(frame(clock))  # released
    g.request_rearm()
    assert g.step(frame(clock)).reason == "ok"
    assert not g.estopped and g.report()["estops"] == 1


def test_estop_and_rearm_asked_for_at_once_leave_it_latched():
    clock = Clock()
    g = gate(clock)
    g.step(frame(clock))
    g.request_rearm()
    g.request_estop()
    assert g.step(frame(clock)).reason == "estop"


def test_the_rearm_button_still_works_after_a_console_estop():
    clock = Clock()
    g = gate(clock)
    g.request_estop()
    g.step(frame(clock))
    assert g.step(frame(clock, left_primary=True)).reason == "ok"


def test_the_status_names_every_headset_and_the_driving_one():
    from xrtk.plugins.console.server import headset_rows

    health = {
        "selected": "PA94",
        "headsets": [
            {"serial": "PA94", "driving": True, "address": "127.0.0.1:5000", "rtt_ms": 3.25,
             "frame_age_s": 0.008, "rates_hz": {"head": 90.0, "controllers": 89.6}},
            {"serial": None, "driving": False, "address": "127.0.0.1:5001", "rtt_ms": None,
             "frame_age_s": None, "rates_hz": {}},
        ],
    }  # fmt: skip
    rows = headset_rows(health)
    assert rows[0] == (
        "headset PA94",
        "DRIVING, 127.0.0.1:5000, rtt 3.2 ms, frame age 8 ms, rates/s head 90, controllers 90",
        "headset",
    )
    assert rows[1][:2] == ("headset (no serial yet)", "connected, 127.0.0.1:5001")
    assert headset_rows({"frames": 3}) == []


def test_a_sinks_latency_is_the_sum_of_its_stages_since_the_last_sample():
    from types import SimpleNamespace

    from xrtk.plugins.console.server import _Plots

    plots = _Plots(SimpleNamespace())

    def health(encode_mean, encode_n, send_mean, send_n):
        stages = {
            "encode": {"mean_us": encode_mean, "count": encode_n},
            "send": {"mean_us": send_mean, "count": send_n},
        }
        return {"streams": [{"target": "127.0.0.1:12345", "stages_us": stages}]}

    assert plots._sink_latency_ms("headset", health(1000.0, 10, 500.0, 10)) == {
        "headset 127.0.0.1:12345": 1.5
    }
    # 10 more frames: encode took 3000 us each, send 500 us: the cumulative means are 2000 and 500
    assert plots._sink_latency_ms("headset", health(2000.0, 20, 500.0, 20)) == {
        "headset 127.0.0.1:12345": 3.5
    }
    assert plots._sink_latency_ms("headset", health(2000.0, 20, 500.0, 20)) == {}  # no new frame: no sample
    assert plots._sink_latency_ms("browser", {"latency_ms": 7}) == {"browser latency": 7.0}
