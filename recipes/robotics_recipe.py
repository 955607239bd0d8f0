"""The recipe on gymnasium-robotics tasks: PointMaze (the ``pointmaze`` preset, the default) and Fetch.

Run::

    .venv/bin/python -m recipes.robotics_recipe [key=value ...]                           # PointMaze, two routes
    .venv/bin/python -m recipes.robotics_recipe --config-name fetch_push [key=value ...]  # Fetch Push
    .venv/bin/python -m recipes.robotics_recipe --config-name fetch_push env.task=robotics/fetch-pick-place

the same runs as ``python -m recipes.metaworld_recipe --config-name pointmaze ...``; the presets' settings are in
``recipes/configs/pointmaze.yaml`` and ``fetch_push.yaml``, every other one in ``recipes/configs/metaworld.yaml``.
Needs the ``robotics`` extra (``pip install -e ".[robotics]"``).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from recipes.metaworld_recipe import run_recipe


@hydra.main(config_path="configs", config_name="pointmaze", version_base=None)
def main(cfg: DictConfig) -> None:
    run_recipe(cfg)


if __name__ == "__main__":
    main()
