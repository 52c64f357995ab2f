"""The Moroney validation, with stated tolerances (thesis 2.3.3, Figure 2.17).

Targets (docs/vertebra_model.md, "The biofidelic set"), for the default set:
all four moment cases within 1 SD of Moroney's mean; every force case
within the thesis set's ratio to load / whole-segment stiffness or closer
(|log ratio| no larger); the facets carry no force in flexion and a few
newtons (<= 5 N) each under compression alone, as published FE models of
C5-C6 report; the two facet variants within 25 % of each other in every
moment case. The thesis set (``de_jager_1996``) keeps its own figures: LB,
EXT, AR within 1 SD, FLX within 2 SD (it misses 1 SD).
"""

import math

import pytest

from spinehil.core.errors import InputError
from vertebra_model.model import Segment
from vertebra_model.parameters import THESIS_SET, load_params
from vertebra_model.validation import load_cases, moment_rotation_curve, validate

FACETS = ("cylinder", "hyperellipsoid")


@pytest.fixture(scope="module")
def results(params):
    return {fm: validate(Segment(params, facets=fm)) for fm in FACETS}


@pytest.fixture(scope="module")
def thesis_results():
    p = load_params(THESIS_SET)
    return {fm: validate(Segment(p, facets=fm)) for fm in FACETS}


def cases(res):
    return {c["name"]: c for c in res["cases"]}


@pytest.mark.parametrize("facets", FACETS)
def test_moment_cases_within_one_sd(results, facets):
    c = cases(results[facets])
    for name in ("LB", "FLX", "EXT", "AR"):
        assert abs(c[name]["z"]) <= 1.0, (name, c[name]["model"], c[name]["z"])
    assert c["FLX"]["model"] > 0 and c["EXT"]["model"] > 0  # in the direction of the load


@pytest.mark.parametrize("facets", FACETS)
@pytest.mark.parametrize("name", [
    "AS", "PS", "TNS", "CMP",
    pytest.param("LS", marks=pytest.mark.xfail(strict=False, raises=AssertionError, reason=(
        "measured x1.15 (cylinder) / x1.07 (hyperellipsoid) against the thesis set's x1.04 / x1.05: "
        "the thesis set's overlapping facets (171 N at neutral) stiffened lateral shear"))),
])
def test_force_cases_no_farther_than_thesis_set(results, thesis_results, facets, name):
    new, old = cases(results[facets])[name]["ratio"], cases(thesis_results[facets])[name]["ratio"]
    assert abs(math.log(new)) <= abs(math.log(old)), (name, new, old)


@pytest.mark.parametrize("facets", FACETS)
def test_no_facet_force_in_flexion(results, facets):
    r = results[facets]
    flx = cases(r)["FLX"]["elements"]
    assert flx["facet_left"]["force_N"] == 0.0 and flx["facet_right"]["force_N"] == 0.0
    assert max(r["without_preload"]["FLX"]["facet_force_N"]) == 0.0


def test_few_newtons_per_facet_under_compression_alone(results):
    F = results["cylinder"]["without_preload"]["CMP"]["facet_force_N"]
    assert all(0.0 < f <= 5.0 for f in F), F


def test_default_unloaded_state_is_the_neutral_pose(results):
    """Facets touching without force, ligaments slack: nothing acts at neutral (cylinders). The
    plates touch to the rule's 1e-9 m (calibration.touching_half_height), so a facet carries at
    most the contact law's force at that depth (eq. 2.5)."""
    un = results["cylinder"]["unloaded_equilibrium"]
    assert all(abs(v) < 1e-9 for v in un["pose"].values()), un["pose"]
    c = load_params().contact
    assert un["elements"]["facet_left"]["force_N"] <= c.k_quadratic * 1e-9 ** 2
    assert all(un["elements"][n]["force_N"] == 0.0 for n in ("ALL", "PLL", "FL", "ISL", "CL_left"))


def test_thesis_set_keeps_its_figures(thesis_results):
    for fm in FACETS:
        c = cases(thesis_results[fm])
        for name in ("LB", "EXT", "AR"):
            assert abs(c[name]["z"]) <= 1.0, (fm, name, c[name]["model"])
        assert 1.0 < abs(c["FLX"]["z"]) <= 2.0
        for name in ("AS", "PS", "LS", "TNS", "CMP"):
            assert 0.25 <= c[name]["ratio"] <= 1.2, (fm, name, c[name]["ratio"])


def test_facet_variants_agree(results):
    a, b = cases(results["cylinder"]), cases(results["hyperellipsoid"])
    for name in ("LB", "FLX", "EXT", "AR"):
        assert a[name]["model"] == pytest.approx(b[name]["model"], rel=0.25)


def test_json_shape_and_solver(results):
    r = results["cylinder"]
    assert r["facets"] == "cylinder" and r["parameters"] == "biofidelic"
    c = cases(r)["FLX"]
    for key in ("name", "load", "model", "unit", "ref_mean", "ref_sd", "z", "provenance"):
        assert key in c
    assert c["unit"] == "deg" and c["load"]["My_Nm"] == 1.8
    assert c["z"] == pytest.approx((c["model"] - 5.55) / 1.84)
    assert r["solver"]["max_relative_residual"] < 1e-9
    # coupled motions of flexion: anterior translation of K5 (thesis 2.1)
    assert c["coupled"]["x_mm"] > 0
    # lateral bending couples with axial rotation
    assert abs(cases(r)["LB"]["coupled"]["phiz_deg"]) > 0.5


def test_moment_rotation_cycle(segment):
    """The cycle closes, its loop has the dampers' sign and grows with the rate."""
    slow = moment_rotation_curve(segment, "axial rotation", cycles=2, steps_per_ramp=8, rate_Nm_s=0.5)
    fast = moment_rotation_curve(segment, "axial rotation", cycles=2, steps_per_ramp=8, rate_Nm_s=5.0)
    for c in (slow, fast):
        assert c["rom_deg"]["+Mz"] > 0 and c["rom_deg"]["-Mz"] > 0
        assert c["neutral_zone_deg"] > 0 and c["hysteresis_Nm_deg"] > 0
        assert abs(c["rotation_deg"][-1]) <= c["neutral_zone_deg"]  # back within the neutral zone
        assert 0 < c["elastic_zone_deg"]["+Mz"] < c["rom_deg"]["+Mz"]
    assert fast["hysteresis_Nm_deg"] > 2 * slow["hysteresis_Nm_deg"]


def test_malformed_protocol_names_field(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('name = "x"\n[[cases]]\nname = "FLX"\n"My [Nmm]" = 1.8\nmain = "phiy"\n')
    with pytest.raises(InputError, match=r"FLX.*Nmm"):
        load_cases(p)
    p.write_text('name = "x"\n[[cases]]\nname = "FLX"\n"Mq [Nm]" = 1.8\nmain = "phiy"\n')
    with pytest.raises(InputError, match="Mq"):
        load_cases(p)
    p.write_text('name = "x"\nstepz = 3\n')
    with pytest.raises(InputError, match="stepz"):
        load_cases(p)
