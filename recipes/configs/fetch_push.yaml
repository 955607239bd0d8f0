# gymnasium-robotics Fetch Push: the recipe's defaults plus what this task needs.
# Run: .venv/bin/python -m recipes.robotics_recipe --config-name fetch_push [key=value ...]
# Findings behind these values: docs/studies/benchmarks_and_experts.md (Fetch).
defaults:
  - metaworld                        # every other setting: recipes/configs/metaworld.yaml
  - _self_

run_dir: runs/robotics/${env.task}_d${demos.num}_n${demos.noise_std}  # outputs of this run
cache_dir: runs/robotics/cache       # stage cache of the gymnasium-robotics runs

env:
  task: robotics/fetch-push          # Fetch's 25 observations + the goal; robotics/fetch-pick-place works the same
  max_episode_steps: 50              # episode cut: Fetch's own limit; the scripted expert needs 15-19 steps

demos:
  num: 20                            # noise-0.1 demos (the expert succeeds 1.00 at noise 0 to 0.3)
