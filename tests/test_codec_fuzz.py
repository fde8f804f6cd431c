"""The codec's contract under fuzzing (issue 30): for any bytes, every message type's decoder returns a
message or raises DecodeError, never anything else. A short run of ``pomona bench fuzz``'s Hypothesis
strategy, seeded from the golden fixtures (the long run: ``pomona bench fuzz --minutes M``)."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings

from services.offline.bench.fuzz import check_one, corpus, fuzz, strategies


def test_the_golden_fixtures_decode_without_a_crash():
    for payload in corpus():
        n, crashes = check_one(payload)
        assert n > 0 and crashes == []


@settings(max_examples=120, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(strategies(corpus()))
def test_any_input_decodes_or_raises_decode_error(payload):
    _, crashes = check_one(payload)
    assert crashes == [], crashes[0][1]


def test_a_crash_would_be_caught(monkeypatch):
    """The check can fail: a decoder raising something else than DecodeError is reported."""
    from proto import codec

    def broken(payload, cls):
        raise IndexError("a bug")

    monkeypatch.setattr(codec, "decode", broken)
    _, crashes = check_one(corpus()[0])
    assert crashes and "IndexError" in crashes[0][1]


def test_bench_fuzz_counts_inputs_for_its_time():
    stats = fuzz(minutes=0.02, seed=1)
    assert stats["inputs"] > len(corpus()) and stats["crashes"] == 0 and stats["decodes"] > stats["inputs"]
