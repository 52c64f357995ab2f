"""The Moroney validation, with stated tolerances (thesis 2.3.3, Figure 2.17).

Tolerances: the moment cases LB, EXT and AR within 1 SD of Moroney's mean;
FLX within 2 SD (it misses 1 SD: docs/vertebra_model.md gives the reason);
the force cases within a factor 0.25-1.2 of load / whole-segment stiffness
(the model is stiffer than the segment data, ARCHITECTURE.md item 10); the
two facet variants within 25 % of each other in every moment case.
"""

import pytest

from spinehil.core.errors import InputError
from vertebra_model.model import Segment
from vertebra_model.validation import load_cases, validate


@pytest.fixture(scope="module")
def results(params):
    return {fm: validate(Segment(params, facets=fm)) for fm in ("cylinder", "hyperellipsoid")}


def cases(res):
    return {c["name"]: c for c in res["cases"]}


@pytest.mark.parametrize("facets", ["cylinder", "hyperellipsoid"])
def test_moment_cases_against_moroney(results, facets):
    c = cases(results[facets])
    for name in ("LB", "EXT", "AR"):
        assert abs(c[name]["z"]) <= 1.0, (name, c[name]["model"])
    assert abs(c["FLX"]["z"]) <= 2.0
    assert c["FLX"]["model"] > 0 and c["EXT"]["model"] > 0  # in the direction of the load


@pytest.mark.parametrize("facets", ["cylinder", "hyperellipsoid"])
def test_force_cases_against_whole_segment_stiffness(results, facets):
    for name in ("AS", "PS", "LS", "TNS", "CMP"):
        c = cases(results[facets])[name]
        assert 0.25 <= c["ratio"] <= 1.2, (name, c["ratio"])


def test_facet_variants_agree(results):
    a, b = cases(results["cylinder"]), cases(results["hyperellipsoid"])
    for name in ("LB", "FLX", "EXT", "AR"):
        assert a[name]["model"] == pytest.approx(b[name]["model"], rel=0.25)


def test_json_shape_and_solver(results):
    r = results["cylinder"]
    assert r["facets"] == "cylinder"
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
