"""Small TorchRL actor / critic factories shared by the offline-loss tests."""

from __future__ import annotations

from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator


def make_actor(obs_keys, obs_dim: int, action_dim: int, *, action_key="action", cells=32):
    """A TanhNormal ProbabilisticActor reading ``obs_keys`` (concatenated by the MLP)."""
    mlp = MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=[cells, cells])
    # The MLP concatenates its inputs; the extractor then splits its output.
    module = TensorDictSequential(
        TensorDictModule(mlp, in_keys=list(obs_keys), out_keys=["params"]),
        TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        distribution_class=TanhNormal,
    )


def make_qvalue(obs_keys, obs_dim, action_dim, *, action_key="action", out_key=None, cells=32):
    """Q(s, a) as a ValueOperator; ``out_key`` defaults to ``"state_action_value"``."""
    mlp = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=[cells, cells])
    out_keys = None if out_key is None else [out_key]
    return ValueOperator(mlp, in_keys=[*obs_keys, action_key], out_keys=out_keys)


def make_value(obs_keys, obs_dim, *, cells=32):
    """V(s) as a ValueOperator writing ``"state_value"``."""
    mlp = MLP(in_features=obs_dim, out_features=1, num_cells=[cells, cells])
    return ValueOperator(mlp, in_keys=list(obs_keys), out_keys=["state_value"])
