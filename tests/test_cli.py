import json

import pytest

from spinehil.cli import main, parse_load_arg
from spinehil.core.errors import InputError


def test_solve_writes_pose_and_elements(tmp_path):
    out = tmp_path / "s.json"
    assert main(["solve", "--load", "Fx=0,Fy=0,Fz=-49,Mx=0,My=1.8,Mz=0", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert set(d["pose"]) == {"x_mm", "y_mm", "z_mm", "phix_deg", "phiy_deg", "phiz_deg"}
    for k in ("ALL", "PLL", "FL", "ISL", "CL_left", "CL_right", "facet_left", "facet_right", "disc"):
        assert k in d["elements"]
    assert "state" in d["elements"]["facet_left"] and "strain" in d["elements"]["FL"]
    assert d["residual"] < 1e-9 and d["iterations"] > 0
    assert d["pose"]["phiy_deg"] > 1.0


@pytest.mark.parametrize("arg,match", [("Fx=0,Mq=1", "Mq"), ("Fz=nan", "not finite"),
                                       ("Fz=-49N", "not a number"), ("Fz", "NAME=VALUE"),
                                       ("Fz=1,Fz=2", "twice")])
def test_bad_load_arguments(arg, match):
    with pytest.raises(InputError, match=match):
        parse_load_arg(arg)


def test_error_exit_and_no_partial_file(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["solve", "--load", "Fz=-9000", "--json", str(out)]) == 2
    assert "cannot be carried" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_misspelled_parameter_file(tmp_path, capsys):
    from vertebra_model import params_path
    bad = tmp_path / "bad.toml"
    bad.write_text((params_path("de_jager_1996")).read_text().replace('"b_f [Ns/m]"', '"bf [Ns/m]"'))
    out = tmp_path / "s.json"
    assert main(["solve", "--load", "My=1", "--params", str(bad), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bf" in err and str(bad) in err
    assert not out.exists()


def test_validate_cli_json_and_plot(tmp_path, capsys):
    j, p = tmp_path / "v.json", tmp_path / "v.png"
    assert main(["validate", "moroney", "--facets", "cylinder", "--json", str(j), "--plot", str(p)]) == 0
    d = json.loads(j.read_text())
    assert d["facets"] == "cylinder" and len(d["cases"]) == 9
    assert "calibrated" in d and "solver" in d
    assert p.stat().st_size > 10000
    assert "FLX" in capsys.readouterr().out


@pytest.mark.parametrize("load, words", [("My=1e308", "beyond"), ("My=1_000", "not a number"),
                                         ("My=0x10", "not a number"), ("Fz=nan", "not finite")])
def test_load_argument_edges_are_clear_errors(load, words, capsys):
    import warnings
    from spinehil import cli
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # no RuntimeWarning before the error
        assert cli.main(["solve", "--load", load, "--json", "unused.json"]) == 2
    assert words in capsys.readouterr().err


def test_a_csv_that_is_not_utf8_is_a_clear_error(tmp_path, capsys):
    from spinehil import cli
    f = tmp_path / "latin1.csv"
    f.write_bytes("t [s],u1 [V]\n0.0,1\n# caf\xe9\n".encode("latin-1"))
    assert cli.main(["identify", "--data", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "line 3: not UTF-8" in err and "Traceback" not in err


def test_a_run_ended_safe_on_timing_says_the_machine_was_busy():
    """The summary of a run that a late stream ended names the machine's load; a safe state for
    any other reason (a limit), or a run done, gets no such line."""
    from spinehil.cli import format_run, starved_hint
    late = {"wall_s": 1.0, "outcome": "safe", "reasons": ["supervisor ended safe: the controller reports its safe state"],
            "processes": {"controller": {"safe_reason": "target wrench answers a pose 15.2 ms old"}}}
    assert "load average" in starved_hint(late) and "cores" in format_run(late)
    stalled = dict(late, reasons=["supervisor ended safe: process model stalled (no heartbeat for 160 ms)"],
                   processes={})
    assert starved_hint(stalled) is not None
    limit = dict(late, processes={"controller": {"safe_reason": "target Fy = 31.50 beyond the protocol's specimen "
                                                                 "limit 30"}})
    assert starved_hint(limit) is None and "load average" not in format_run(limit)
    assert starved_hint({"outcome": "done", "reasons": [], "processes": {}}) is None
    lease = dict(late, reasons=["supervisor ended safe: process recorder is dead (liveliness lost)"], processes={})
    assert starved_hint(lease) is not None                       # the recorder ran on: its lease ran out
    assert starved_hint(dict(lease, died={"recorder": -9})) is None   # it did die
