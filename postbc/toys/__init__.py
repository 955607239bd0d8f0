"""The toy studies behind the toy recipes: each module takes the recipe's settings (an ``argparse`` namespace).

=================================  =====================================================================
``postbc.toys.coverage``           the coverage toy (contextual bandit): BC / sigma-BC / PostBC per seed,
                                   pretrained and Best-of-N-finetuned (``recipes/coverage_toy.py``)
``postbc.toys.coverage_report``    its summary over seeds (bootstrap intervals), table and plot
``postbc.toys.fork_study``         every policy family on ``toy/fork``: closed loop and the fork-state
                                   test (``recipes/toy_fork.py``)
``postbc.toys.fork_report``        its summary rows, table and plots
=================================  =====================================================================

The modules are imported one by one (``from postbc.toys import fork_study``): nothing here is re-exported.
"""
