"""Population studies (spinehil.population, docs/population.md): the spread file, the
sampling, one Dask study of a few specimens, the table and corridors, bad input."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from spinehil import population as pop
from spinehil.core.errors import ParameterError

SHORT_IMPLANT = """
name = "short_implant"
description = "test: 50 N preload, one flexion/extension cycle of 1 Nm at 1 Hz"
mode = "implant"
frame = "segment"

[specimen]
type = "elastomeric"

[preload]
"Fz [N]" = -50.0
"ramp [s]" = 0.3
"hold [s]" = 0.1

[[segment]]
type = "cycle"
name = "flexion/extension"
wave = "sine"
"frequency [Hz]" = 1.0
cycles = 1
[segment.axes.My]
"amplitude [Nm]" = 1.0
"""


@pytest.fixture(scope="module")
def spread():
    return pop.load_spread()


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Three specimens, statics only, on a one-worker in-process LocalCluster."""
    client, cluster = pop.client_for(None, 1, processes=False)
    try:
        s = pop.population(None, 3, seed=7, client=client)
    finally:
        client.close()
        cluster.close()
    out = tmp_path_factory.mktemp("population")
    return s, pop.write_outputs(s, out)


def test_spread_file_has_sources_and_targets(spread):
    assert len(spread.factors) >= 3
    for f in spread.factors:
        assert f.source.strip() and f.targets
        assert 0 < f.lo <= 1 <= f.hi


def test_samples_in_bounds_with_the_declared_spread(spread):
    F = pop.sample_factors(spread, 20000, seed=1)
    for j, f in enumerate(spread.factors):
        x = F[:, j]
        assert np.all((x >= f.lo) & (x <= f.hi)), f.name
        inner = x[(x > f.lo) & (x < f.hi)]              # away from the clip
        if f.distribution == "lognormal":
            assert abs(np.median(x) - 1.0) < 0.03, f.name
            # the log-SD of a clipped lognormal is at most the declared one, and close to it
            sig = math.sqrt(math.log1p(f.spread ** 2))
            assert 0.8 * sig < np.log(x).std() <= 1.02 * sig, f.name
        else:
            assert abs(x.mean() - 1.0) < 0.01 and 0.8 * f.spread < x.std() <= 1.02 * f.spread, f.name
        assert len(inner) > 0.9 * len(x)
    assert np.array_equal(F, pop.sample_factors(spread, 20000, seed=1))
    assert not np.array_equal(F[:10], pop.sample_factors(spread, 10, seed=2))


def test_every_corner_of_the_bounds_is_a_valid_parameter_set(spread):
    """The validation of vertebra_model/parameters.py accepts the clipped extremes."""
    lo = np.array([f.lo for f in spread.factors])
    hi = np.array([f.hi for f in spread.factors])
    for F in (lo, hi, np.where(np.arange(len(lo)) % 2, lo, hi)):
        p = pop.specimen_params(spread, F)
        assert p.disc.k_phix > 0


def test_factor_scales_the_base_parameter(spread):
    from vertebra_model.parameters import load_params
    base = load_params(spread.base)
    F = np.ones(len(spread.factors))
    F[spread.names.index("ligament_ALL")] = 2.0
    F[spread.names.index("geometry_scale")] = 1.1
    p = pop.specimen_params(spread, F)
    assert p.ligaments[0].F_max == pytest.approx(2 * base.ligaments[0].F_max)
    assert p.ligaments[0].eps_max == pytest.approx(base.ligaments[0].eps_max)
    assert p.ligaments[1].l0 == pytest.approx(1.1 * base.ligaments[1].l0)
    assert p.r_K6_K5 == pytest.approx(1.1 * base.r_K6_K5)
    assert p.disc.k_phix == pytest.approx(base.disc.k_phix)


def test_study_table_and_corridors(study, spread):
    s, paths = study
    assert [r["status"] for r in s["results"]] == ["ok"] * 3
    with open(paths[0]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    head = list(rows[0])
    for col in ["specimen", "status", "time_s", "FLX_deg", "EXT_deg", "LB_deg", "AR_deg", "AS_mm", "FLX_z"]:
        assert col in head
    assert [c for c in head if c.startswith("factor_")] == [f"factor_{n}" for n in spread.names]
    F = np.array([[float(r[f"factor_{n}"]) for n in spread.names] for r in rows])
    assert len({tuple(r) for r in F.round(6)}) == 3                 # the specimens differ
    for j, f in enumerate(spread.factors):
        assert np.all((F[:, j] >= f.lo) & (F[:, j] <= f.hi))
    assert len({r["FLX_deg"] for r in rows}) == 3                   # and so do their motions
    for case, c in s["corridors"].items():
        lo, med, hi = map(np.array, (c["p05"], c["median"], c["p95"]))
        assert np.all(lo <= med) and np.all(med <= hi), case
        assert c["load"][0] == 0 and c["load"][-1] > 0
    assert paths[3].stat().st_size > 0


def test_study_is_reproducible(study, spread):
    """The same seed draws the same factors, and a specimen's result is a pure function of
    its task (here one specimen rerun outside Dask)."""
    s, _ = study
    F = pop.sample_factors(spread, 3, seed=7)
    assert np.allclose([r["factors"] for r in s["results"]], F)
    again = pop.run_specimen({"index": 1, "factors": F[1].tolist(), "params": pop.specimen_params(spread, F[1]),
                              "protocol": None})
    assert again["moroney"] == s["results"][1]["moroney"]


def _bad(tmp_path, text):
    p = tmp_path / "spread.toml"
    p.write_text(text)
    return p


GOOD = """
[meta]
base = "de_jager_1996"
[factors.disc]
distribution = "lognormal"
"cv [-]" = 0.3
"min [-]" = 0.5
"max [-]" = 2.0
keys = ["disc.k_phix"]
source = "test"
"""


@pytest.mark.parametrize("old, new, field", [
    ('"cv [-]" = 0.3', '"cvv [-]" = 0.3', "cvv"),
    ('distribution = "lognormal"', 'distribution = "uniform"', "distribution"),
    ('keys = ["disc.k_phix"]', 'keys = ["disc.k_phi_x"]', "disc.k_phi_x"),
    ('"min [-]" = 0.5', '"min [-]" = -0.5', "bounds"),
    ('"cv [-]" = 0.3', '"cv [N]" = 0.3', "cv [N]"),
    ('source = "test"', '', "source"),
    ('base = "de_jager_1996"', 'base = "no_such_set"', "base"),
])
def test_bad_spread_file_names_the_field(tmp_path, old, new, field):
    assert old in GOOD
    p = _bad(tmp_path, GOOD.replace(old, new))
    with pytest.raises(ParameterError, match="factors.disc|meta") as e:
        pop.load_spread(p)
    assert field in str(e.value)
    pop.load_spread(_bad(tmp_path, GOOD))                           # the good one loads


def test_cli_bad_spread_exits_2_and_writes_nothing(tmp_path, capsys):
    from spinehil.cli import main
    p = _bad(tmp_path, GOOD.replace('distribution = "lognormal"', 'distribution = "uniform"'))
    out = tmp_path / "out"
    assert main(["population", "--n", "2", "--spread", str(p), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "spinehil: error:" in err and "distribution" in err
    assert not out.exists()


@pytest.mark.slow
def test_implant_population_on_two_worker_processes(tmp_path):
    """Two specimens with a short implant protocol in lockstep on two worker processes:
    the implant's range of motion and load share beside the intact specimens'."""
    proto = tmp_path / "short_implant.toml"
    proto.write_text(SHORT_IMPLANT)
    s = pop.population(str(proto), 2, "elastomeric", seed=3, workers=2)
    assert s["engine"]["workers"] == 2
    assert [r["status"] for r in s["results"]] == ["ok", "ok"]
    for r in s["results"]:
        lk = r["lockstep"]
        assert lk["hil_rom_My_deg"] > 0 and lk["intact_rom_My_deg"] > 0 and lk["implanted_rom_My_deg"] > 0
        assert 0 < lk["implant_moment_share_My"] < 1.5
        assert 0 < lk["disc_compression_share_My"] < 2
    paths = pop.write_outputs(s, tmp_path / "out")
    head = paths[0].read_text().splitlines()[0].split(",")
    assert "rom_ratio_My" in head and "implant_moment_share_My" in head
    b = s["lockstep"]["hil_rom_My_deg"]
    assert b["p05"] <= b["median"] <= b["p95"]
