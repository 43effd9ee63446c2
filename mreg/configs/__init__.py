"""The default configs of the ``mreg`` commands: one file with ``get_config()`` per command.

They ship with the package, so ``mreg simulate`` (``simulate.py``), ``mreg register``
(``register.py``), ``mreg train`` / ``mreg evaluate`` (``train_segmenter.py``,
``train_localiser.py``) and the others run from any directory; ``mreg CMD --config PATH`` takes
another file. The configs of the experiment scripts live in the repository's
``experiments/configs``. Files are read with ``mreg.config.load_config(CONFIGS_DIR / NAME)``.
"""

from pathlib import Path

CONFIGS_DIR = Path(__file__).resolve().parent
