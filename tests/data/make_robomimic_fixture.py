"""Write ``robomimic_tiny.hdf5``: a small file in robomimic's documented layout, written with h5py alone.

It stands for a file that robomimic's own tools wrote (robomimic does not install next to postbc's
pinned stack): float64 arrays, ``states``, a low-dimensional and an image observation key, sparse
0/1 rewards with ``dones`` at the last step, ``data`` attrs ``total`` and ``env_args``, and MH-style
filter keys under ``mask/``. Three demos of lengths 4, 6 and 5 with seeded values. Run from the repo
root to regenerate it (the test checks its values against this script's arrays)::

    .venv/bin/python -m tests.data.make_robomimic_fixture
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

PATH = Path(__file__).with_name("robomimic_tiny.hdf5")
LENGTHS = (4, 6, 5)
ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}}
MASKS = {"train": ["demo_0", "demo_2"], "valid": ["demo_1"], "better": ["demo_2"], "okay": ["demo_0", "demo_1"]}


def arrays(i: int, steps: int) -> dict[str, np.ndarray]:
    """The seeded arrays of demo ``i`` (float64, as robomimic stores them)."""
    rng = np.random.default_rng(100 + i)
    eef = rng.normal(size=(steps + 1, 3))
    obj = rng.normal(size=(steps + 1, 10))
    rewards = np.zeros(steps)
    rewards[-1] = 1.0
    dones = np.zeros(steps, dtype=np.int64)
    dones[-1] = 1
    return {"robot0_eef_pos": eef, "object": obj, "actions": rng.uniform(-1, 1, size=(steps, 7)),
            "rewards": rewards, "dones": dones, "states": rng.normal(size=(steps, 32))}  # fmt: skip


def main() -> None:
    with h5py.File(PATH, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(LENGTHS)
        data.attrs["env_args"] = json.dumps(ENV_ARGS)
        for i, steps in enumerate(LENGTHS):
            a = arrays(i, steps)
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = steps
            demo.attrs["model_file"] = "<mujoco model='tiny'/>"
            for key in ("actions", "rewards", "dones", "states"):
                demo.create_dataset(key, data=a[key])
            for key in ("robot0_eef_pos", "object"):
                demo.create_dataset(f"obs/{key}", data=a[key][:-1])
                demo.create_dataset(f"next_obs/{key}", data=a[key][1:])
            image = np.full((steps, 4, 4, 3), i, dtype=np.uint8)
            demo.create_dataset("obs/agentview_image", data=image)
            demo.create_dataset("next_obs/agentview_image", data=image)
        for name, demos in MASKS.items():
            f.create_dataset(f"mask/{name}", data=np.array(demos, dtype="S"))


if __name__ == "__main__":
    main()
