"""toy/fork: which policy families keep both routes around the obstacle, and which average into it?

``toy/fork`` (:mod:`postbc.envs.fork`) has one decision point F = (0, -0.27) right below a diamond
obstacle. The expert leaves F along (-1, 1) or (+1, 1), 50/50 per episode; the average of the two,
(0, 1), hits the obstacle's lower apex in one step. A policy that models the action distribution
keeps both routes; one that regresses the conditional mean averages them at F.

Every family below is trained on the *same* demonstrations (``--demos`` expert episodes, noise 0,
configurations from the "demo" pool), with the same normalizer, chunk length and update budget
(``--steps``; tokens get ``--token-steps``, its updates being ~5x dearer):

* diffusion (DDIM), flow matching (Euler), BeT (k-means bins + offsets), tokens (autoregressive
  uniform bins) and MSE regression.

Metrics, per family:

* closed loop on held-out "eval" configurations (``--eval-episodes``, chunks executed receding-horizon:
  ``--action-steps`` of every ``--horizon``-step chunk, then a new query): success with a Wilson 95%
  interval, collision and timeout rates, and the route split among successes (left share, by
  :func:`postbc.envs.fork.route_of`);
* open loop at the fork state: ``--fork-samples`` first actions of sampled chunks at F, classified
  left / averaged / right by :func:`postbc.envs.fork.fork_action_histogram` (|a_x| <= 0.5 is "averaged").

Outputs in ``--out`` (default ``runs/toy_fork``): one ``<family>.json`` per finished family (a stopped
run resumes and skips them), ``toy_fork.json`` (all results), ``toy_fork_histogram.png`` (fork-action
histogram) and ``toy_fork_trajectories.png`` (sampled closed-loop trajectories, one panel per family).
``--publish`` copies the JSON and both PNGs to ``recipes/results/``. The study itself is library code,
:mod:`postbc.toys.fork_study` (settings, families, evaluation) and :mod:`postbc.toys.fork_report`.

Run::

    RL_LOGGING_LEVEL=WARNING .venv/bin/python -m recipes.toy_fork --publish

Measured wall time of the defaults: 20.5 minutes on 2 CPU cores shared with other jobs (load average
~9): tokens 19 minutes in one worker (3000 updates at ~2.6/s), the other four families 18 minutes in the
other (4000 updates each at 14-23/s). Measured on the same box at load ~5, one tokens update took 0.11 s
and one diffusion update 0.027 s, so an idle 2-core machine should need roughly half that.

Budget caveat (measured, seed 0, 100 eval episodes): 4000 updates do not fully converge diffusion. With
``--steps 8000`` it reaches success 0.92 [0.85, 0.96] (collision 0.08, left share 0.41, fork actions
0.34 / 0.28 / 0.39) against 0.72 [0.62, 0.80] at the default 4000, and its loss falls from 0.024 to 0.014.
BeT likewise: 0.82 [0.73, 0.88] (collision 0.15, timeout 0.03, left share 0.51) at 8000 against 0.55 at
4000. The default stays at 4000 to keep the run near 15 minutes on shared cores; raise it when time allows.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from postbc._moved import moved_names
from postbc.toys.fork_report import format_table
from postbc.toys.fork_study import parse_args, run

PUBLISH_DIR = Path(__file__).parent / "results"
MOVED = {"postbc.toys.fork_study": ("ENV", "FAMILIES", "make_demos", "fork_observations", "build", "eval_env",
                                    "episode_summary", "closed_loop", "fork_test", "run_family", "run_expert"),
         "postbc.toys.fork_report": ("summary_rows", "plot_trajectories", "plot_histogram")}  # fmt: skip

__getattr__ = moved_names(__name__, {name: module for module, names in MOVED.items() for name in names})


def main(argv=None) -> dict:
    args = parse_args(argv)
    summary = run(args)
    print(format_table(summary["table"]))
    if args.publish:
        PUBLISH_DIR.mkdir(parents=True, exist_ok=True)
        for f in ("toy_fork.json", "toy_fork_histogram.png", "toy_fork_trajectories.png"):
            shutil.copy(args.out / f, PUBLISH_DIR / f)
    print(f"results: {args.out / 'toy_fork.json'}")
    return summary


if __name__ == "__main__":
    main()
