"""The pass rule of ``spinehil bench faults`` (spinehil/bench_faults.py): a case passes only on
what it measured."""
from spinehil.bench_faults import HOLD_N, OBSERVE_S, _passes


def _attack(**kw):
    row = {"case": "valves of an older run", "expected_outcome": "done", "outcome": "done", "exit_ok": True,
           "recording_ok": True, "time_to_safe_ms": None, "worst_wrench_N": 1.0, "worst_moment_Nm": 0.1,
           "observed_s": OBSERVE_S}
    row.update(kw)
    return row


def test_an_attack_that_changed_nothing_passes():
    assert _passes(_attack())


def test_an_attack_observed_for_no_time_does_not_pass():
    # the observer heard no sensors after the harm: nothing shows the attack changed nothing
    assert not _passes(_attack(worst_wrench_N=None, worst_moment_Nm=None, observed_s=0.0))
    assert not _passes(_attack(observed_s=0.5 * OBSERVE_S))


def test_an_attack_that_moved_the_wrench_or_tripped_does_not_pass():
    assert not _passes(_attack(worst_wrench_N=HOLD_N + 0.1))
    assert not _passes(_attack(worst_moment_Nm=1.0))
    assert not _passes(_attack(time_to_safe_ms=5.0))
