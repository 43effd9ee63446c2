"""Every experiment script takes the mreg commands' interface: ``--config`` (its default in
experiments/configs/<name>.py), ``--config.a.b=v`` overrides and ``--out``, through ``mreg.cli.script_main``."""

import ast
from pathlib import Path

import pytest

from mreg.cli import script_main
from mreg.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "experiments").glob("*.py"))


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_script_runs_through_script_main_with_its_config(script):
    assert len(load_config(ROOT / "experiments" / "configs" / f"{script.stem}.py")) > 0
    tree = ast.parse(script.read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
    called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert "argparse" not in imported
    assert "script_main" in called


def test_script_main_writes_the_resolved_config_and_results(tmp_path):
    import json

    seen = {}

    def fn(cfg, out_dir):
        seen["cfg"], seen["out"] = cfg, out_dir
        return {"repeats": cfg.repeats}

    config = ROOT / "experiments" / "configs" / "bench_models.py"
    assert script_main(fn, config, ["--out", str(tmp_path / "run"), "--config.repeats=2"]) == 0
    assert seen["out"] == tmp_path / "run" and seen["cfg"].batch == 1
    assert json.loads((tmp_path / "run" / "config.json").read_text())["repeats"] == 2
    assert json.loads((tmp_path / "run" / "results.json").read_text()) == {"repeats": 2}
    assert script_main(fn, config, ["--out", str(tmp_path / "bad"), "--config.no_such_key=1"]) == 2
