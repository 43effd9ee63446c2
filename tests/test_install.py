"""mreg installed outside its checkout: ``pip install`` into a folder, then the commands from another one.

The package is built from a copy of pyproject.toml, README.md and mreg/ (no network: no build
isolation, so the environment's setuptools and wheel, from the ``dev`` extras, build it) into
``site/``; every command then runs with ``PYTHONPATH=site`` and its working directory in another
temporary folder, so neither the checkout's configs nor its files are within reach. The default
configs and the shipped checkpoints come from the installed package, the meshes from
``$MREG_ANATOMY_DIR``.
"""

import importlib.util
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from mreg.sim.anatomy import anatomy_dir
from mreg.sim.defaults import tidy_overrides

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _can_build_wheels():
    import setuptools

    major, minor = (int(x) for x in setuptools.__version__.split(".")[:2])
    return importlib.util.find_spec("wheel") is not None or (major, minor) >= (70, 1)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if not _can_build_wheels():
        msg = "building the package without isolation needs wheel (pip install -e '.[dev]')"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(os.path.join(ROOT, name), src / name)
    shutil.copytree(os.path.join(ROOT, "mreg"), src / "mreg", ignore=shutil.ignore_patterns("__pycache__"))
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(site), str(src)], check=True, timeout=600, cwd=tmp)
    work = tmp / "work"
    work.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site), MREG_ANATOMY_DIR=str(anatomy_dir().resolve()))
    env.pop("MREG_MODELS_DIR", None)
    return site, work, env


def _run(args, work, env, **kw):
    return subprocess.run(args, cwd=work, env=env, capture_output=True, text=True, timeout=600, **kw)


def _mreg(site, work, env, *args):
    """``python -m mreg ARGS`` in ``work``; the run folder's results.json."""
    p = _run([sys.executable, "-m", "mreg", *args], work, env)
    assert p.returncode == 0, p.stderr[-3000:]
    out = work / args[args.index("--out") + 1]
    return json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_installed_package_runs_simulate_register_and_evaluate_elsewhere(installed):
    site, work, env = installed
    where = _run([sys.executable, "-c", "import mreg, mreg.configs; print(mreg.__file__); print(mreg.configs.CONFIGS_DIR)"],
                 work, env)
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout

    no_meshes = _run([sys.executable, "-m", "mreg", "simulate", "--out", "sim0"], work,
                     {k: v for k, v in env.items() if k != "MREG_ANATOMY_DIR"})
    assert no_meshes.returncode == 2 and "MREG_ANATOMY_DIR" in no_meshes.stderr, no_meshes.stderr[-2000:]
    assert "Traceback" not in no_meshes.stderr

    sim = _mreg(site, work, env, "simulate", "--out", "sim", "--config.static.n_poses=1",
                "--config.static.frames_per_pose=1", "--config.workers=1", "--config.previews=False",
                "--config.camera.noise=False", *(f"--config.{o}" for o in tidy_overrides()))
    assert sim["n_frames"] == 1
    frame = np.load(work / "sim" / "frames" / "000000.npz")
    femur = frame["valid"] & (frame["label"] == 1)
    np.savez(work / "points.npz", points=frame["xyz"][femur])
    np.savetxt(work / "init.txt", np.linalg.inv(frame["T_cam_femur"]))  # T_model_points: the truth

    model = str(anatomy_dir().resolve() / "FemurR.stl")  # the tidy bench's femur, in its file frame
    reg = _run([str(site / "bin" / "mreg"), "register", "--model", model, "--points", "points.npz", "--init", "init.txt",
                "--out", "reg"], work, env)
    assert reg.returncode == 0, reg.stderr[-3000:]
    res = json.loads((work / "reg" / "results.json").read_text())
    assert res["ok"] and res["n_points"] == int(femur.sum()), res

    ev = _mreg(site, work, env, "evaluate", "segmenter", "--out", "ev", "--config.eval.sim_sessions=1",
               "--config.eval.sim_poses=1")
    assert ev["checkpoint"].startswith(str(site / "mreg" / "shipped_models")) and ev["n_images"] >= 1
    assert 0.0 <= ev["weighted_iou"] <= 1.0
