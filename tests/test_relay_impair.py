"""The relay's impairment decisions on a fake clock: no sockets, no sleeps.

`Impairer` is given each datagram with its arrival time and asked, at the exact times it names
(`Impairer.next_wakeup`), what is due; so every assertion here is on exact times and counts.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from plant_sim.relay import (
    REORDER_HOLD,
    Impairer,
    Impairments,
    Outage,
    RelayConfig,
    add_arguments,
    config_from_args,
)
from plant_sim.relay.config import TO_SERVICE, TO_VEHICLE, flags

Arrival = tuple[float, int, bytes]  # (time [s], direction, datagram)
Emission = tuple[float, int, bytes]  # (time [s], direction, datagram)

PERIOD = 0.01  # [s] between arrivals, the paper's control period


def _payload(i: int) -> bytes:
    return i.to_bytes(4, "big") * 4


def _index(data: bytes) -> int:
    return int.from_bytes(data[:4], "big")


def _run(imp: Impairer, arrivals: list[Arrival]) -> list[Emission]:
    """Feed ``arrivals`` (in time order) and poll at every time the impairer names; return what
    it emitted and when, until nothing is pending."""
    out: list[Emission] = []

    def poll_until(t: float) -> None:
        while (due := imp.next_wakeup()) <= t and due < math.inf:
            out.extend((due, d, data) for d, data in imp.poll(due))

    for t, direction, data in arrivals:
        poll_until(t)
        imp.receive(direction, data, t)
        out.extend((t, d, data) for d, data in imp.poll(t))  # due at once (no delay)
    poll_until(math.inf)
    return out


def _stream(n: int, direction: int = TO_VEHICLE, t0: float = 0.0) -> list[Arrival]:
    return [(t0 + i * PERIOD, direction, _payload(i)) for i in range(n)]


def _balanced(imp: Impairer, emitted: list[Emission], direction: int) -> bool:
    c = imp.counts[direction]
    sent = sum(1 for _, d, _ in emitted if d == direction)
    return c.received - c.dropped + c.duplicated == sent


def test_a_perfect_link_passes_everything_at_once_in_order():
    imp = Impairer(RelayConfig())
    arrivals = _stream(50)
    assert _run(imp, arrivals) == arrivals
    assert imp.next_wakeup() == math.inf


def test_loss_drops_the_seeded_fraction_each_direction_on_its_own_stream():
    n, p = 5000, 0.3
    imp = Impairer(RelayConfig.symmetric(Impairments(loss=p), seed=11))
    emitted = _run(imp, sorted(_stream(n, TO_VEHICLE) + _stream(n, TO_SERVICE)))
    for direction in (TO_VEHICLE, TO_SERVICE):
        c = imp.counts[direction]
        assert c.received == n
        assert abs(c.dropped - p * n) < 4.5 * math.sqrt(p * (1 - p) * n)
        assert _balanced(imp, emitted, direction)
    assert imp.counts[TO_VEHICLE].dropped != imp.counts[TO_SERVICE].dropped

    def kept(seed: int, imps: Impairments) -> list[int]:
        out = _run(Impairer(RelayConfig.symmetric(imps, seed=seed)), _stream(400))
        return sorted({_index(data) for _, _, data in out})

    # The same seed, the same datagrams lost, whatever else the link does (fixed draws).
    assert kept(11, Impairments(loss=p)) == kept(11, Impairments(loss=p, duplicate=0.5))
    assert kept(11, Impairments(loss=p)) != kept(12, Impairments(loss=p))


def test_delay_and_jitter_stay_within_their_bounds_and_jitter_reorders():
    delay, jitter = 0.030, 0.010  # [s]
    imp = Impairer(RelayConfig(to_vehicle=Impairments(delay=delay, jitter=jitter), seed=1))
    arrivals = _stream(1000)
    emitted = _run(imp, arrivals)
    late = np.array([t - arrivals[_index(data)][0] for t, _, data in emitted])  # [s]
    assert late.size == 1000
    assert late.min() >= delay - jitter - 1e-12 and late.max() <= delay + jitter + 1e-12
    assert abs(late.mean() - delay) < 1e-3
    order = [_index(data) for _, _, data in emitted]
    assert order != sorted(order)  # a jitter wider than the period reorders ...
    assert imp.counts[TO_VEHICLE].reordered == 0  # ... but that is not ``reorder``


def test_a_jitter_wider_than_the_delay_never_sends_before_arrival():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(delay=0.002, jitter=0.010), seed=2))
    arrivals = _stream(500)
    late = [t - arrivals[_index(data)][0] for t, _, data in _run(imp, arrivals)]
    assert min(late) == 0.0 and max(late) <= 0.012 + 1e-12


def test_only_the_direction_configured_is_delayed():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(delay=0.05), seed=3))
    arrivals = sorted(_stream(20, TO_VEHICLE) + _stream(20, TO_SERVICE))
    for t, direction, data in _run(imp, arrivals):
        expected = arrivals[0][0] + _index(data) * PERIOD
        expected += 0.05 if direction == TO_VEHICLE else 0.0
        assert t == pytest.approx(expected, abs=1e-12)


def test_reorder_swaps_a_datagram_with_the_next_one():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(reorder=1.0)))
    emitted = _run(imp, _stream(6))
    # 0 held, sent right after 1; 2 held, after 3; 4 held, after 5: adjacent swaps.
    assert [_index(data) for _, _, data in emitted] == [1, 0, 3, 2, 5, 4]
    assert [t for t, _, _ in emitted] == pytest.approx([0.01, 0.01, 0.03, 0.03, 0.05, 0.05])
    assert imp.counts[TO_VEHICLE].reordered == 3


def test_a_held_datagram_goes_out_alone_after_the_hold():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(reorder=1.0)))
    imp.receive(TO_VEHICLE, b"alone", 2.0)
    assert imp.poll(2.0) == []
    assert imp.next_wakeup() == 2.0 + REORDER_HOLD
    assert imp.poll(2.0 + REORDER_HOLD - 1e-9) == []
    assert imp.poll(2.0 + REORDER_HOLD) == [(TO_VEHICLE, b"alone")]
    assert imp.counts[TO_VEHICLE].reordered == 0  # nothing overtook it


def test_duplicate_sends_a_second_copy_right_after_the_first():
    imp = Impairer(RelayConfig(to_service=Impairments(duplicate=1.0)))
    arrivals = _stream(10, TO_SERVICE)
    emitted = _run(imp, arrivals)
    assert emitted == [a for a in arrivals for _ in range(2)]
    assert imp.counts[TO_SERVICE].duplicated == 10
    assert _balanced(imp, emitted, TO_SERVICE)


def test_corrupt_flips_one_bit_and_keeps_the_length():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(corrupt=1.0), seed=5))
    arrivals = _stream(200)
    emitted = _run(imp, arrivals)
    assert len(emitted) == 200
    for (_, _, sent), (_, _, got) in zip(arrivals, emitted, strict=True):
        assert len(got) == len(sent)
        flipped = int.from_bytes(sent, "big") ^ int.from_bytes(got, "big")
        assert flipped.bit_count() == 1
    assert imp.counts[TO_VEHICLE].corrupted == 200
    # An empty datagram has no bit to flip: it passes as it is, not counted.
    imp.receive(TO_VEHICLE, b"", 5.0)
    assert imp.poll(5.0) == [(TO_VEHICLE, b"")]
    assert imp.counts[TO_VEHICLE].corrupted == 200


def test_an_outage_drops_everything_both_ways_in_its_window_and_logs_it():
    lines: list[str] = []
    config = RelayConfig(outages=(Outage(1.0, 0.5),), outage_from="start")
    imp = Impairer(config, log=lines.append)
    imp.start(10.0)  # the relay clock starts here
    arrivals = sorted(_stream(300, TO_VEHICLE, 10.0) + _stream(300, TO_SERVICE, 10.0))
    emitted = _run(imp, arrivals)
    kept = {(d, _index(data)) for _, d, data in emitted}
    for t, direction, data in arrivals:
        in_window = 1.0 <= round(t - 10.0, 9) < 1.5
        assert ((direction, _index(data)) in kept) != in_window, (t, direction)
    for direction in (TO_VEHICLE, TO_SERVICE):
        c = imp.counts[direction]
        assert c.dropped == c.dropped_outage == 50
    assert lines == [
        "plant_sim relay: outage from t=1 s for 0.5 s (relay clock)",
        "plant_sim relay: outage over at t=1.500 s (relay clock)",
    ]


def test_an_outage_keeps_what_was_scheduled_before_it_opened():
    config = RelayConfig(
        to_vehicle=Impairments(delay=0.2), outages=(Outage(0.05, 1.0),), outage_from="start"
    )
    imp = Impairer(config)
    imp.start(0.0)
    imp.receive(TO_VEHICLE, b"early", 0.0)
    imp.receive(TO_VEHICLE, b"late", 0.1)  # in the window: dropped
    assert imp.next_wakeup() == pytest.approx(0.2)
    assert imp.poll(0.2) == [(TO_VEHICLE, b"early")]
    assert imp.counts[TO_VEHICLE].dropped_outage == 1


def test_the_relay_clock_starts_with_the_first_datagram_by_default():
    imp = Impairer(RelayConfig(outages=(Outage(0.0, 0.095),)))  # outage_from="first-packet"
    imp.start(0.0)  # ignored: the clock starts at the first datagram, at 100 s
    emitted = _run(imp, _stream(20, TO_SERVICE, 100.0))
    assert sorted(_index(data) for _, _, data in emitted) == list(range(10, 20))


def test_impair_after_gives_a_clean_start_then_the_impaired_link():
    config = RelayConfig.symmetric(Impairments(loss=1.0, delay=0.5), impair_after=0.2)
    imp = Impairer(config)
    emitted = _run(imp, _stream(50, TO_VEHICLE, 3.0))  # the clock starts at 3 s
    assert [_index(data) for _, _, data in emitted] == list(range(20))  # 3.00 .. 3.19 s
    assert all(t == 3.0 + _index(data) * PERIOD for t, _, data in emitted)  # no delay either
    assert imp.counts[TO_VEHICLE].dropped == 30


def test_discard_counts_what_is_still_pending():
    imp = Impairer(RelayConfig(to_vehicle=Impairments(delay=1.0, duplicate=1.0, reorder=1.0)))
    for t, direction, data in _stream(3):
        imp.receive(direction, data, t)
    # 0 and 1 scheduled (two copies each), 2 held (two copies).
    imp.discard()
    c = imp.counts[TO_VEHICLE]
    assert c.discarded_at_stop == 6
    assert c.received - c.dropped + c.duplicated == c.discarded_at_stop
    assert imp.next_wakeup() == math.inf and imp.poll(math.inf) == []


def test_an_invalid_configuration_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"to_service\.loss: expected a probability in \[0, 1\]"):
        Impairer(RelayConfig(to_service=Impairments(loss=1.5)))
    with pytest.raises(ValueError, match=r"to_vehicle\.jitter: expected a finite time >= 0 s"):
        Impairer(RelayConfig(to_vehicle=Impairments(jitter=-1.0)))
    with pytest.raises(ValueError, match=r"seed: expected an integer >= 0, got True"):
        Impairer(RelayConfig(seed=True))


# -- The field table: one row per flag --------------------------------------------------------


def _relay_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="relay")
    add_arguments(p)
    return p


def test_every_setting_is_one_flag_and_round_trips_through_it():
    options = [o for a in _relay_parser()._actions for o in a.option_strings]
    assert len(options) == len(set(options))
    for cls in (Impairments, RelayConfig):
        for f, flag in flags(cls):
            assert options.count(flag.name(f)) == 1, f.name
    config = RelayConfig(
        to_vehicle=Impairments(loss=0.2, delay=0.01, jitter=0.002, corrupt=0.01),
        to_service=Impairments(loss=0.05, delay=0.01, duplicate=0.1, reorder=0.3),
        outages=(Outage(4.0, 2.0), Outage(10.0, 0.5)),
        outage_from="start",
        impair_after=1.5,
        seed=9,
        duration=30.0,
    )
    base = ["--listen", "127.0.0.1:0", "--forward", "127.0.0.1:9"]
    assert config_from_args(_relay_parser().parse_args([*base, *config.cli_args()])) == config
    assert config_from_args(_relay_parser().parse_args(base)) == RelayConfig()
