"""The generative BC policies, side by side on demos with two modes.

At every state the demonstrator goes either left (-0.6) or right (+0.6), half the time each. A policy
that regresses the mean (MSE) goes straight ahead, which no demo does; the generative families
(diffusion, flow matching, the Behavior Transformer's bins + offsets, quantized tokens) keep both modes.
All share one contract: ``policy(td)`` writes an env-unit chunk ``"action"`` ``[*B, H, A]``,
``policy.sample(td, n)`` draws ``n`` chunks, and one TorchRL ``LossModule`` per family trains it.
"""

import torch
from tensordict import TensorDict

from postbc.data import Normalizer, demo_buffer
from postbc.losses import BeTLoss, DiffusionLoss, FlowMatchingLoss, RegressionLoss, TokenLoss
from postbc.modules import BeTPolicy, DiffusionPolicy, FlowPolicy, RegressionPolicy, TokenPolicy
from postbc.train import pretrain

torch.manual_seed(0)
N, H = 2000, 2
obs = torch.rand(N, 2) * 2 - 1  # (N, 2)
side = torch.randint(0, 2, (N, 1)).float() * 2 - 1  # (N, 1): -1 or +1, the mode of each demo
action = torch.cat([0.6 * side, 0.2 * obs[:, :1]], -1) + 0.02 * torch.randn(N, 2)  # (N, 2)
demos = TensorDict(observation=obs, action=action, episode=torch.arange(N) // 20, batch_size=[N])
normalizer = Normalizer.fit(demos)  # observation and action scales shared by every policy
buffer = demo_buffer(demos, batch_size=256, horizon=H, seed=0)

mlp = {"width": 64, "num_blocks": 2}
transformer = {"width": 32, "depth": 1, "num_heads": 2, "dropout": 0.0}
families = {
    "regression (MSE)": (RegressionPolicy(2, 2, horizon=H, normalizer=normalizer, **mlp), RegressionLoss),
    "diffusion": (DiffusionPolicy(2, 2, horizon=H, normalizer=normalizer, num_inference_steps=8, **mlp),
                  DiffusionLoss),
    "flow matching": (FlowPolicy(2, 2, horizon=H, normalizer=normalizer, num_steps=8, **mlp), FlowMatchingLoss),
    "BeT": (BeTPolicy(2, 2, horizon=H, normalizer=normalizer, num_bins=8, **transformer), BeTLoss),
    "tokens": (TokenPolicy(2, 2, horizon=H, normalizer=normalizer, num_bins=16, **transformer), TokenLoss),
}
families["BeT"][0].fit_bins(buffer[:]["action"], buffer[:]["action_is_pad"], seed=0)  # k-means bins, once

probe = TensorDict(observation=torch.zeros(1, 2), batch_size=[1])  # one state, many samples
for name, (policy, loss_cls) in families.items():
    pretrain(loss_cls(policy), buffer, steps=200, lr=3e-3, progress=False)
    first = policy.sample(probe, 1000)[:, 0, 0, 0]  # (1000,): x of the first action of each sampled chunk
    left, right = (first < -0.3).float().mean().item(), (first > 0.3).float().mean().item()
    print(f"{name:18s} left {left:.2f}  right {right:.2f}  between {1 - left - right:.2f}")
    if name != "regression (MSE)":  # both modes kept, little mass between them (uniform in the box: 0.30)
        assert min(left, right) > 0.15 and 1 - left - right < 0.25, f"{name} lost a mode or smeared them"
