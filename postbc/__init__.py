"""postbc: Posterior Behavioral Cloning and generative BC policies that RL finetuning can lift, on TorchRL.

PostBC fits a bootstrap ensemble to a few demonstrations, estimates the posterior covariance of the
expert's action at every demo state, and pretrains a generative policy on posterior-noised targets
``a + alpha w, w ~ N(0, Cov(s))``: plain BC where the data is dense, entropy over the actions the
expert might have taken where it is sparse. Everything is a TorchRL / tensordict piece:

==========================  =================================================================
``postbc.data``             demos: ``collect_demos``, ``save_demos`` / ``load_demos``,
                            ``demo_buffer`` (chunked replay buffer), ``Normalizer``,
                            ``chunk_transitions`` / ``offline_to_online_buffer`` (demos for critics)
``postbc.posterior``        ``PosteriorEnsemble`` (K bootstrapped regressors, per-state covariance),
                            tabular PostBC
``postbc.transforms``       ``PosteriorNoise`` / ``IsotropicNoise`` (replay-buffer targets),
                            ``ExecuteChunk`` (a chunk as one env step), ``NoiseToAction`` (DSRL)
``postbc.modules``          ``DiffusionPolicy``, ``FlowPolicy``, ``BeTPolicy``, ``TokenPolicy``,
                            ``RegressionPolicy``; ``BestOfNActor``, ``DiffusionChainActor``
``postbc.losses``           a TorchRL ``LossModule`` per family (PostBC = ``set_keys(action="action_target")``);
                            DSRL / DPPO / Best-of-N builders and losses
``postbc.train``            ``pretrain``; ``run_finetuning`` on a ``FinetuneSchedule`` with ``DSRLFinetuner``,
                            ``BestOfNFinetuner``, ``DPPOFinetuner`` (and ``finetune_*`` shortcuts)
``postbc.evaluate``         ``evaluate``: success rate with a Wilson interval, chunked execution
``postbc.envs``             Meta-World and toy envs with explicit configuration pools, scripted experts
``postbc.keys``             the tensordict key names every class defaults to
``postbc.pipeline``         the recipe's stages (demos, ensemble, pretraining, finetuning, ``run``) from a typed
                            config, the stage cache, seeded streams, run directories
``postbc.metrics``,         IQM / stratified bootstrap intervals, learning-curve AUC;
``postbc.plots``            learning curves and markdown tables
==========================  =================================================================

>>> import postbc
>>> isinstance(postbc.__version__, str)
True
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("postbc")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0.0.0+unknown"
