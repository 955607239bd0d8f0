"""The recipe on Push-T (gym-pusht, state observations) with the ``pusht`` preset.

Run::

    .venv/bin/python -m recipes.pusht_recipe pretrain.method=[bc,postbc] [key=value ...]

the same run as ``python -m recipes.metaworld_recipe --config-name pusht ...``; the preset's settings are in
``recipes/configs/pusht.yaml``, every other one in ``recipes/configs/metaworld.yaml``. Needs the ``pusht`` extra
(``pip install -e ".[pusht]"``).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from recipes.metaworld_recipe import run_recipe


@hydra.main(config_path="configs", config_name="pusht", version_base=None)
def main(cfg: DictConfig) -> None:
    run_recipe(cfg)


if __name__ == "__main__":
    main()
