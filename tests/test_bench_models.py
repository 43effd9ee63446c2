"""experiments/bench_models.py times the shipped models as configured, beside the fixed widths."""

import importlib.util
import json
from pathlib import Path

from mreg.train.checkpoint import SHIPPED_MODELS_DIR

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_models", ROOT / "experiments" / "bench_models.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_variants_hold_the_shipped_models_input_shapes():
    b = _bench()
    unet, loc = b.variants("unet", 2), b.variants("localiser", 1)
    assert set(unet) == set(loc) == {"default", "paper", "shipped"}
    seg_cfg = json.loads((SHIPPED_MODELS_DIR / "segmenter" / "config.json").read_text())
    loc_cfg = json.loads((SHIPPED_MODELS_DIR / "localiser" / "config.json").read_text())
    assert unet["shipped"][1] == (2, 128, 128, seg_cfg["model"]["in_channels"])
    assert unet["shipped"][0].base_width == seg_cfg["model"]["base_width"]
    assert unet["default"][1] == (2, 128, 128, 4) and unet["paper"][0].base_width == 64
    assert loc["shipped"][1] == (1,) + tuple(loc_cfg["data"]["input_hw"]) + (3,)
