"""The ``mreg`` command.

Every subcommand takes ``--config PATH`` (a file with ``get_config()``; by
default the command's own in ``mreg/configs``, shipped with the package), any
number of ``--config.a.b=value`` overrides and ``--out DIR``; it writes the
resolved config and a results.json to DIR.
Subcommands are plain functions ``run(cfg, out_dir, args) -> results dict``
registered in ``COMMANDS``; their modules are imported only when called.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from mreg.config import ConfigError, UserError, load_config, write_run_files
from mreg.configs import CONFIGS_DIR


def _no_args(sp):
    pass


def _track_args(sp):
    sp.add_argument("--source", default=None,
                    help="sim | realsense[:SERIAL] | recording (.bag/.db3) | folder of frame records (default: the config's)")


def _network_arg(sp):
    from mreg.train.commands import add_network_arg  # light: no jax import

    add_network_arg(sp)


def _report_args(sp):
    sp.add_argument("dir", help="a run folder with results.json (e.g. of mreg demo)")


# name -> (module:function, default config file, help, add_extra_args(subparser))
COMMANDS = {
    "demo": ("mreg.demo:run", "demo.py",
             "the paper's static and dynamic experiments, shortened, on the twin with the shipped models: "
             "paper-vs-mreg table, report folder (report.md, plots, results.json)", _no_args),
    "simulate": ("mreg.sim.run:run", "simulate.py", "render simulated D415 frames of the exposed knee", _no_args),
    "make-dataset": ("mreg.data.make:run", "dataset.py", "simulate, auto-label and store a training dataset", _no_args),
    "train": ("mreg.train.commands:train_cmd", "train_segmenter.py",
              "train the localiser or the segmenter (mreg train localiser|segmenter)", _network_arg),
    "sweep": ("mreg.train.commands:sweep_cmd", "sweep.py", "vmapped hyperparameter sweep: table + validation-curve plot", _no_args),
    "evaluate": ("mreg.train.commands:evaluate_cmd", "train_segmenter.py",
                 "evaluate a trained checkpoint (mreg evaluate segmenter|localiser)", _network_arg),
    "register": ("mreg.registration.register_cli:run", "register.py",
                 "register a point set (PLY/NPZ, camera frame) to a femur mesh in its own file frame",
                 lambda sp: __import__("mreg.registration.register_cli", fromlist=["add_args"]).add_args(sp)),
    "track": ("mreg.tracking.run:run", "track.py",
              "the online pipeline on a frame source: poses.jsonl, timings, errors where the truth is known", _track_args),
    "record": ("mreg.io.realsense:record_cmd", "record.py",
               "record a live RealSense D415 to OUT/recording.db3 (needs a camera)", _no_args),
    "export-recording": ("mreg.io.realsense:export_cmd", "export_recording.py",
                         "write frame records (--frames DIR) into a librealsense recording, OUT/recording.db3 "
                         "or --recording FILE.db3",
                         lambda sp: __import__("mreg.io.realsense", fromlist=["add_export_args"]).add_export_args(sp)),
    "report": ("mreg.demo:report_cmd", None, "rebuild DIR/report.md and its plots from DIR/results.json", _report_args),
}


RUN_FOLDER_COMMANDS = ("report",)  # commands that take a run folder (``dir``) instead of --config / --out


def _split_overrides(argv):
    """Pull ``--config.a.b=v`` / ``--config.a.b v`` out of argv."""
    rest, overrides = [], []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--config."):
            body = a[len("--config."):]
            if "=" not in body:
                if i + 1 >= len(argv):
                    raise ConfigError(f"override {a} has no value")
                body = f"{body}={argv[i + 1]}"
                i += 1
            overrides.append(body)
        else:
            rest.append(a)
        i += 1
    return rest, overrides


def build_parser():
    p = argparse.ArgumentParser(prog="mreg", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, (_, cfg_file, help_, add_args) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_)
        if name not in RUN_FOLDER_COMMANDS:
            sp.add_argument("--config", default=str(CONFIGS_DIR / cfg_file) if cfg_file else None,
                            help=f"config file (default: mreg/configs/{cfg_file} of the package)")
            sp.add_argument("--out", default=f"runs/{name}", help="output directory")
        add_args(sp)
    sp = sub.add_parser("experiment", help="run experiments/NAME.py (a full experiment or benchmark) with its own "
                                           "--config / --config.a.b=v / --out; without NAME: the list")
    sp.add_argument("name", nargs="?")
    sp.add_argument("args", nargs=argparse.REMAINDER)
    return p


def _resolve(target):
    mod, fn = target.split(":")
    return getattr(importlib.import_module(mod), fn)


def persistent_compilation_cache():
    """Compiled XLA programs kept on disk between runs ($MREG_CACHE_DIR/jax, else ~/.cache/mreg/jax), so a
    command's jitted solvers and networks compile once per machine, not once per run. JAX reads these
    settings from the environment when it is first imported; an explicit setting wins."""
    import os

    root = Path(os.environ.get("MREG_CACHE_DIR") or Path.home() / ".cache" / "mreg")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(root / "jax"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def experiments_dir():
    """The experiment scripts: $MREG_EXPERIMENTS_DIR, else ./experiments (a checkout of mreg)."""
    import os

    return Path(os.environ.get("MREG_EXPERIMENTS_DIR") or "experiments")


def run_experiment(argv):
    """``mreg experiment NAME [--config ...] --out DIR``: experiments/NAME.py run as a script with the
    rest of the arguments (its own ``--config`` / ``--config.a.b=v`` / ``--out`` interface)."""
    import runpy

    root = experiments_dir()
    names = sorted(p.stem for p in root.glob("*.py")) if root.is_dir() else []
    if not argv or argv[0].startswith("-"):
        raise UserError("usage: mreg experiment NAME [--config.a.b=v ...] --out DIR; experiments in "
                        f"{root}: {', '.join(names) or 'none (run from a checkout or set MREG_EXPERIMENTS_DIR)'}")
    if argv[0] not in names:
        raise UserError(f"no experiment {argv[0]!r} in {root.resolve()} (known: {', '.join(names) or 'none'})")
    script = root / f"{argv[0]}.py"
    saved = sys.argv
    sys.argv = [str(script), *argv[1:]]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = saved
    return 0


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if "jax" not in sys.modules:
        persistent_compilation_cache()
    try:
        if argv and argv[0] == "experiment":
            return run_experiment(argv[1:])
        rest, overrides = _split_overrides(argv)
        args = build_parser().parse_args(rest)
        target = COMMANDS[args.command][0]
        if args.command in RUN_FOLDER_COMMANDS:  # over an existing run folder: no config, no run files of its own
            print(f"wrote {_resolve(target)(args.dir)}")
            return 0
        cfg = load_config(args.config, overrides) if args.config else None
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        results = _resolve(target)(cfg, out, args)
        path = write_run_files(out, cfg, results)
        print(json.dumps(results, indent=2, default=str)[:4000])
        print(f"wrote {path}")
        return 0
    except (ConfigError, UserError, FileNotFoundError) as e:
        print(f"mreg: error: {e}", file=sys.stderr)
        return 2


def script_main(fn, default_config, argv=None, description=None):
    """The ``--config PATH --config.a.b=v --out DIR`` interface for an experiment script: loads the
    config, calls ``fn(cfg, out_dir) -> results``, writes DIR/config.json and DIR/results.json."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        rest, overrides = _split_overrides(argv)
        p = argparse.ArgumentParser(description=description)
        p.add_argument("--config", default=str(default_config))
        p.add_argument("--out", required=True, help="output directory")
        args = p.parse_args(rest)
        cfg = load_config(args.config, overrides)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        results = fn(cfg, out)
        path = write_run_files(out, cfg, results)
        print(f"wrote {path}")
        return 0
    except (ConfigError, UserError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
