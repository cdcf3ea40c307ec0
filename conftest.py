import os

# dm_control picks a rendering backend at import; nothing here renders, and there is no display.
os.environ.setdefault("MUJOCO_GL", "egl")

import torch

# Small MLPs on a shared 2-core machine: one thread is as fast as two and far faster under load.
torch.set_num_threads(1)
