# Push-T (gym-pusht, state observations): the recipe's defaults plus what this task needs.
# Run: .venv/bin/python -m recipes.pusht_recipe [key=value ...]
# Findings behind these values: docs/studies/benchmarks_and_experts.md (Push-T).
defaults:
  - metaworld                        # every other setting: recipes/configs/metaworld.yaml
  - _self_

run_dir: runs/pusht/${env.task}_d${demos.num}_n${demos.noise_std}  # outputs of this run
cache_dir: runs/pusht/cache          # stage cache of this task's runs

env:
  task: pusht/push-t                 # gym-pusht's PushT-v0, success = coverage > 0.95
  max_episode_steps: 300             # episode cut: gym-pusht's own limit; the planner expert needs ~126 steps

demos:
  num: 50                            # successful planner demos (BC from 20 or 50 stays far below the expert)
  noise_std: 0.0                     # the planner succeeds 1.00 at noise 0 and 0.57 at 0.1
