"""The hypothesis space and the selection (docs/residual.md): the right element named, the bounds
enforced, the null record quiet, the joint refit recovering true parameters, an effect seen
only in one phase of the record found. Short records of the benchmark's own generators
(spinehil.residual.corpus) at seeds the benchmark does not use; the corpus itself runs in
``spinehil bench residual``."""

from __future__ import annotations

import numpy as np
import pytest

from spinehil.residual import corpus
from spinehil.residual.analysis import analyse_channels, lattice_step
from spinehil.residual.space import GAIN_BOUND, Hyper, Term

SEED = 7          # the benchmark's seeds start at 20000 (bench_residual.SEED0) and 50000 (null records)


def _rec(kind, style, effects, duration_s=20.0, seed=SEED):
    return corpus.GENERATORS[kind](style, effects, seed, duration_s)


def test_null_record_is_quiet():
    """Noise only: nothing searched or nothing claimed."""
    rep, _, _ = analyse_channels(_rec("actuator", "steps", {}), "actuator")
    assert rep["verdict"] == "no missing effect" and rep["effects"] == []


def test_leg_fault_names_the_leg_and_its_gain():
    """Leg 4's load cell reads 6 % low (its true force 1.06 x the reading), seen only in the TCP
    wrench: the answer names leg 4 and a gain of +6 % (target: within 1 percentage point)."""
    rep, _, _ = analyse_channels(_rec("platform", "multisine", {"leg_force_gain": {"leg": 4, "gain_error": 0.06}}),
                                 "platform")
    assert rep["verdict"] == "effect found"
    e = rep["effects"][0]
    assert e["name"] == "leg_force_gain" and e["targets"] == ["leg 4"] and e["kind"] == "platform"
    assert e["parameters"]["gain_error"] == pytest.approx(0.06, abs=0.01)
    assert 0 < e["terms"][0]["stderr"]["gain_error"] < 0.01
    assert e["share_of_structure"] > 0.9


def test_joint_refit_recovers_both_time_constants():
    """A valve lag (30 ms) and a sensor drift (tau 8 s) at once: both named, both time constants
    within 10 % of the truth (each fitted with the other's parameters free)."""
    ch = _rec("actuator", "multisine", {"valve_lag": {"tau_s": 0.03}, "drift": {"offset_N": 8.0, "tau_s": 8.0}})
    rep, _, _ = analyse_channels(ch, "actuator")
    by = {e["name"]: e for e in rep["effects"]}
    assert {"valve_lag", "drift"} <= set(by), [e["description"] for e in rep["effects"]]
    assert by["valve_lag"]["parameters"]["tau [s]"] == pytest.approx(0.03, rel=0.1)
    q1 = next(tm for tm in by["drift"]["terms"] if tm["target"] == "Q1")
    assert q1["parameters"]["tau [s]"] == pytest.approx(8.0, rel=0.1)
    assert q1["parameters"]["amplitude [N]"] == pytest.approx(8.0, rel=0.1)


def test_bounds_are_enforced():
    """A fit outside a physical bound is refused: a gain error beyond +-50 %, a negative
    damping, a time constant longer than the record."""
    t = Term(name="sensor_gain", level="sensor", kind="sensor", target="Q1", channels=("Q1",),
             coefs=("offset [N]", "gain_error"),
             physical=lambda h, b: {"gain_error": float(b[1])},
             bounds=lambda p: [] if abs(p["gain_error"]) <= GAIN_BOUND else ["gain beyond 50 %"])
    assert t.violations(np.zeros(0), np.array([0.0, -1.66])) and not t.violations(np.zeros(0), np.array([0.0, 0.2]))
    ch = _rec("actuator", "multisine", {})
    from spinehil.residual import baselines, data as rdata
    from spinehil.core.channels import Channels
    from spinehil.residual.space import channel_terms
    base = baselines.build("actuator", rdata.check(Channels(ch, source="test"), "actuator"))
    terms = {x.name: x for x in channel_terms(base, "Q1", base.outputs["Q1"], -1.0)}
    assert terms["viscous_friction"].violations(np.zeros(0), np.array([+500.0]))     # feeds energy in
    assert not terms["viscous_friction"].violations(np.zeros(0), np.array([-500.0]))
    assert terms["drift"].violations(np.array([100.0]), np.array([0.0, 1.0]))         # 100 s in a 20 s record
    assert terms["creep"].violations(np.array([1.0]), np.array([+100.0]))            # negative creep stiffness
    assert terms["drift"].hypers[0].hi <= 20.0 and terms["creep"].hypers[0].hi <= 10.0


def test_bound_breaking_fit_is_refused_not_reported():
    """The load cell reads 1.8 x the force (+80 %): no reported effect carries a gain error
    beyond 50 %, and the refused list says why."""
    ch = _rec("actuator", "multisine", {"sensor_gain": {"gain": 1.8, "offset_N": 0.0}})
    rep, _, _ = analyse_channels(ch, "actuator")
    for e in rep["effects"]:
        for tm in e["terms"]:
            g = tm["parameters"].get("gain_error")
            assert g is None or abs(g) <= GAIN_BOUND
    assert any("gain" in v for r in rep["refused"] for v in r["violations"])


def test_every_sample_is_held_out_once_and_creep_on_holds_is_timed():
    """The blocks tile the record (every phase held out somewhere); creep on a ramp-and-hold
    record (Maxwell, tau 4 s) is named with its time constant (target within 15 %), not as a
    time constant longer than the hold."""
    ch = _rec("actuator", "ramp_hold", {"creep": {"k_N_per_m": 3000.0, "tau_s": 4.0}}, duration_s=30.0)
    rep, res, _ = analyse_channels(ch, "actuator")
    blocks = res["blocks"]
    assert blocks[0].start == 0 and blocks[-1].stop == res["n"]
    assert all(a.stop == b.start for a, b in zip(blocks[:-1], blocks[1:]))
    assert rep["effects"] and rep["effects"][0]["name"] == "creep", [e["description"] for e in rep["effects"]]
    assert rep["effects"][0]["parameters"]["tau [s]"] == pytest.approx(4.0, rel=0.15)


def test_quantised_channel_is_seen_as_a_lattice():
    rng = np.random.default_rng(0)
    y = 2.5 * np.round(rng.normal(0, 20, 5000) / 2.5)
    assert lattice_step(y) == pytest.approx(2.5)
    assert lattice_step(rng.normal(0, 20, 5000)) is None


def test_hyper_grid_inside_bounds():
    """Every hyper-parameter grid of the space lies within its bounds."""
    ch = _rec("actuator", "ramp_hold", {})
    from spinehil.residual import baselines, data as rdata
    from spinehil.core.channels import Channels
    from spinehil.residual.space import hypotheses
    base = baselines.build("actuator", rdata.check(Channels(ch, source="test"), "actuator"))
    for t in hypotheses(base):
        for h in t.hypers:
            assert isinstance(h, Hyper) and h.lo <= min(h.grid) + 1e-12 and max(h.grid) <= h.hi + 1e-12, (t.label, h)


def test_corpus_covers_the_classes():
    """The benchmark's corpus: >= 40 records, null records under three excitation styles on
    every model kind, >= 5 cases with two effects, every level of the space on each kind where
    it applies, out-of-space cases; its seeds are not this file's."""
    cs = corpus.cases()
    assert len(cs) >= 40
    assert {(c["kind"], c["style"]) for c in cs if c["class"] == "null"} >= {
        (k, s) for k in ("actuator", "vertebra", "platform") for s in corpus.STYLES}
    assert sum(len(c["expect"]) >= 2 for c in cs) >= 5
    fam = {(c["kind"], f) for c in cs for fs, _ in c["expect"] for f in fs}
    for need in [("actuator", "transport_delay"), ("actuator", "dead_band"), ("actuator", "saturation_high"),
                 ("actuator", "valve_lag"), ("actuator", "actuator_parameter"), ("actuator", "sensor_lag"),
                 ("actuator", "quantisation"), ("actuator", "hinge_above"), ("actuator", "creep"),
                 ("vertebra", "element_stiffness"), ("vertebra", "element_gap"), ("vertebra", "crosstalk"),
                 ("vertebra", "mount_rotation"), ("vertebra", "hysteresis"), ("platform", "leg_force_gain"),
                 ("platform", "leg_length_offset"), ("platform", "crosstalk")]:
        assert need in fam, need
    assert {c["kind"] for c in cs if c["outside"]} == {"actuator", "vertebra", "platform"}
    from spinehil.bench_residual import SEED0
    assert SEED0 != SEED and all(c["seed"] != SEED for c in corpus.null_cases(60))
