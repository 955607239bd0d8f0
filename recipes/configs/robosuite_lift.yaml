# robosuite Lift: the recipe's defaults plus what DSRL needs on this task (the preset a user gets by naming it).
# Run: .venv/bin/python -m recipes.metaworld_recipe --config-name robosuite_lift finetune.method=dsrl_na [key=value ...]
# The DSRL settings were chosen on tuning seeds >= 100 and the "finetune" pool only, before the reported seeds ran
# (docs/studies/dsrl_lift.md, "After the chunk-reward fix").
defaults:
  - metaworld                        # every other setting: recipes/configs/metaworld.yaml
  - _self_

run_dir: runs/robosuite/${env.task}_d${demos.num}_n${demos.noise_std}  # outputs of this run
cache_dir: runs/robosuite/cache      # stage cache of this task's runs

env:
  task: robosuite/lift               # robosuite Lift (Panda, OSC_POSE, 20 Hz), sparse success - 1 reward
  max_episode_steps: 200             # episode cut: the scripted expert succeeds in ~46 steps, BC in 60-150

finetune:
  dsrl:
    utd_ratio: 0.3                   # gradient steps per env step (reference: 1.875 at width 2048); 0.6 was no better on the tuning seed
    alpha_init: 0.1                  # DSRL-NA temperature at start in scaled-reward units: the reference's 1.0 on the unscaled reward x reward_scale 0.1

eval:
  other_actor_episodes: 20           # the sampled actor beside the deterministic one at every point after the first
