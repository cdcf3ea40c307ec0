import torch

# Doctests of the package run in the same process as the tests: keep them single-threaded too.
torch.set_num_threads(1)
