"""Test-wide settings: one torch thread (the suite runs on 2 shared cores), quiet torchrl logging.

One intra-op thread is 15-20x faster than two for the suite's tiny networks on a loaded 2-core box.
It is set for the session and again around every test, because closing a TorchRL batched env
(SerialEnv/ParallelEnv) raises torch's thread count back.
"""

import os

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _one_thread_session():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _one_thread(_one_thread_session):
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(1)
