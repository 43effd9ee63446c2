import json

import pytest

from mreg import cli
from mreg.config import ConfigError, load_config

CFG = '''
import ml_collections
def get_config():
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.rate = 0.5
    c.name = "x"
    c.sub = ml_collections.ConfigDict({"size": (4, 5), "on": True})
    return c
'''


@pytest.fixture
def cfg_file(tmp_path):
    p = tmp_path / "c.py"
    p.write_text(CFG)
    return p


def test_overrides_are_typed(cfg_file):
    c = load_config(cfg_file, ["seed=3", "rate=1", "sub.size=(1, 2)", "sub.on=False", "name=abc"])
    assert c.seed == 3 and c.rate == 1.0 and isinstance(c.rate, float)
    assert c.sub.size == (1, 2) and c.sub.on is False and c.name == "abc"


@pytest.mark.parametrize("bad,msg", [("sede=1", "unknown config key 'sede'"), ("sub.sise=1", "sub has no field 'sise'"),
                                     ("seed=abc", "has type int"), ("sub.on=1", "is a bool"), ("seed", "key=value")])
def test_bad_overrides_are_clear(cfg_file, bad, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(cfg_file, [bad])


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.py")


def test_cli_unknown_key_is_a_clean_error(cfg_file, tmp_path, capsys):
    rc = cli.main(["simulate", "--config", str(cfg_file), "--config.nope=1", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "unknown config key 'nope'" in capsys.readouterr().err


def test_cli_writes_config_and_results(cfg_file, tmp_path, monkeypatch):
    import types, sys

    mod = types.ModuleType("mreg_fake_cmd")
    mod.run = lambda cfg, out, args: {"seed_seen": cfg.seed}
    monkeypatch.setitem(sys.modules, "mreg_fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("mreg_fake_cmd:run", None, "test", cli._no_args))
    out = tmp_path / "run"
    assert cli.main(["fake", "--config", str(cfg_file), "--config.seed=7", "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text()) == {"seed_seen": 7}
    assert json.loads((out / "config.json").read_text())["seed"] == 7


def test_mreg_experiment_lists_and_refuses_unknown_names(capsys):
    assert cli.main(["experiment"]) == 2
    err = capsys.readouterr().err
    assert "usage: mreg experiment NAME" in err and "twin_stats" in err and "depth_correction" in err
    assert cli.main(["experiment", "no_such_experiment", "--out", "x"]) == 2
    assert "no experiment 'no_such_experiment'" in capsys.readouterr().err


@pytest.mark.slow
def test_mreg_experiment_runs_a_script_with_its_config_interface(tmp_path):
    out = tmp_path / "bench"
    assert cli.main(["experiment", "bench_camera", "--config.repeats=1", "--out", str(out)]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["repeats"] == 1
    assert json.loads((out / "results.json").read_text())
    assert cli.main(["experiment", "bench_camera", "--config.no_such_key=1", "--out", str(out)]) == 2
