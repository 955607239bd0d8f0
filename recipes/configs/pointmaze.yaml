# gymnasium-robotics PointMaze on a two-route map: the recipe's defaults plus what this task needs.
# Run: .venv/bin/python -m recipes.robotics_recipe [key=value ...]
# Findings behind these values: docs/studies/benchmarks_and_experts.md (PointMaze).
defaults:
  - metaworld                        # every other setting: recipes/configs/metaworld.yaml
  - _self_

run_dir: runs/robotics/${env.task}_d${demos.num}_n${demos.noise_std}  # outputs of this run
cache_dir: runs/robotics/cache       # stage cache of the gymnasium-robotics runs

env:
  task: robotics/pointmaze-fork      # a 7 x 7 ring around a 3 x 3 block, start and goal on opposite sides
  max_episode_steps: 300             # episode cut: the route-drawing expert needs 173-178 steps

demos:
  num: 10                            # BC keeps both routes and succeeds 1.00 from 10 noise-0.1 demos
