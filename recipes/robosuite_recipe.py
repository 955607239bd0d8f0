"""The recipe on robosuite Lift (robomimic's task): ``recipes.metaworld_recipe`` with the ``robosuite_lift`` preset.

Run::

    .venv/bin/python -m recipes.robosuite_recipe finetune.method=dsrl_na [key=value ...]

the same run as ``python -m recipes.metaworld_recipe --config-name robosuite_lift ...``; the preset's settings
are in ``recipes/configs/robosuite_lift.yaml``, every other one in ``recipes/configs/metaworld.yaml``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from recipes.metaworld_recipe import run_recipe


@hydra.main(config_path="configs", config_name="robosuite_lift", version_base=None)
def main(cfg: DictConfig) -> None:
    run_recipe(cfg)


if __name__ == "__main__":
    main()
