"""The recipe on robosuite Lift (robomimic's task): ``recipes.metaworld_recipe`` with the ``robosuite_lift`` preset.

Run::

    .venv/bin/python -m recipes.robosuite_recipe finetune.method=dsrl_na [key=value ...]

the same run as ``python -m recipes.metaworld_recipe --config-name robosuite_lift ...``; the preset's settings
are in ``recipes/configs/robosuite_lift.yaml``, every other one in ``recipes/configs/metaworld.yaml``.
"""

from __future__ import annotations

import logging
import os

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from postbc.pipeline import run


@hydra.main(config_path="configs", config_name="robosuite_lift", version_base=None)
def main(cfg: DictConfig) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    run(cfg, hydra_output=HydraConfig.get().runtime.output_dir)  # a config that fails its checks leaves no folder


if __name__ == "__main__":
    main()
