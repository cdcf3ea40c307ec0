"""Step 1 of EDAS: a one-step dynamics model f(s, a) -> s' as a TensorDictModule."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.modules import MLP
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from torchrl_edas.data import (
    RunningMoments,
    chunks,
    flatten,
    split_indices,
    transitions,
    unflatten,
)
from torchrl_edas.utils import check_positive, key_str, make_generator

__all__ = ["VAL_SAMPLES", "DynamicsModel"]

VAL_SAMPLES = 1 << 16
"""The validation error is measured on at most this many held-out transitions (a fixed random
subset of them), so that its cost does not grow with the data."""


class _ResidualMLP(nn.Module):
    """``s' = s + delta(s, a)``: an MLP on normalized inputs predicting the normalized delta.

    Predicting the delta matters for EDAS: a translation of s then moves the prediction by
    exactly the same offset unless the network itself depends on s, so what the equivariance
    loss measures is the physics the network learned, not how well it copies s to s'.
    """

    def __init__(
        self, *, num_cells: Sequence[int], activation_class: type[nn.Module], noise: bool
    ) -> None:
        super().__init__()
        self.num_cells = list(num_cells)
        self.activation_class = activation_class
        self.noise = noise
        self.mlp: MLP | None = None
        self.log_var: MLP | None = None
        self.state_shapes: list[torch.Size] = []

    def build(self, state_shapes: list[torch.Size], action_size: int, stats: dict) -> None:
        self.state_shapes = state_shapes
        n_state = sum(math.prod(s) for s in state_shapes)

        def mlp() -> MLP:
            return MLP(
                in_features=n_state + action_size,
                out_features=n_state,
                num_cells=self.num_cells,
                activation_class=self.activation_class,
            )

        self.mlp = mlp()
        # A separate network for the noise: the mean is then fitted exactly as without it.
        self.log_var = mlp() if self.noise else None
        for name, value in stats.items():
            self.register_buffer(name, value.to(torch.float32))

    def normalized_input(self, states: Sequence[torch.Tensor], action: torch.Tensor):
        x = flatten([*states, action], action.shape[:-1]).to(torch.float32)
        return (x - self.in_loc) / self.in_scale

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.mlp is None:
            raise RuntimeError("DynamicsModel is not fitted yet: call model.fit(data) first")
        states, action = tensors[:-1], tensors[-1]
        x = self.normalized_input(states, action)
        delta = self.mlp(x) * self.out_scale + self.out_loc
        # The residual is added in the state's own dtype: float64 data keeps its precision.
        shapes = self.state_shapes
        out = [s + d.to(s.dtype) for s, d in zip(states, unflatten(delta, shapes), strict=True)]
        if self.log_var is not None:
            std = (0.5 * self.log_var(x)).exp() * self.out_scale
            out += [d.to(s.dtype) for s, d in zip(states, unflatten(std, shapes), strict=True)]
        return tuple(out)


class DynamicsModel(TensorDictModule):
    """A learned one-step model ``f(s, a) -> s'`` of the environment (EDAS, step 1).

    A :class:`~tensordict.nn.TensorDictModule` that reads the state keys and the action and
    writes ``("next", k)`` for every state key, the env-step convention of TorchRL: any
    TensorDictModule with the same in/out keys can replace it in :class:`BoundLearner`.

    The network is TorchRL's :class:`~torchrl.modules.MLP` on standardized inputs (state and
    action, each dimension scaled by the data's mean and standard deviation) predicting the
    standardized delta ``s' - s``, which is added back to ``s``. :meth:`fit` computes those
    statistics from the data and builds and trains the network, from scratch each time.
    Inputs may be float64 (dm_control): they are cast to float32 for the network, and the
    predicted delta is added to ``s`` in the input's dtype.

    Keyword Args:
        state_keys: the state entries, e.g. ``["position", "velocity"]``.
        action_key: the action entry. Default ``"action"``.
        next_key: where next states live: ``(next_key, k)``. Default ``"next"``.
        num_cells: hidden layer sizes of the MLP. Default ``(128, 128)``.
        activation_class: the MLP's activation. Default :class:`torch.nn.SiLU`.
        scale_key: if given, the model also predicts its own noise: a second MLP of the same
            size writes ``(scale_key, k)``, the standard deviation of ``s'`` for each state
            key, trained on the Gaussian negative log-likelihood of the mean's residuals
            (the mean is fitted exactly as without it). :class:`BoundLearner` with the same
            ``scale_key`` then tells noisy regions from clean ones (see its docstring).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_edas import DynamicsModel
        >>> g = torch.Generator().manual_seed(0)
        >>> x, a = torch.randn(512, 1, generator=g), torch.randn(512, 1, generator=g)
        >>> data = TensorDict({"x": x, "action": a, "next": {"x": x + 0.1 * a}}, [512])
        >>> model = DynamicsModel(state_keys=["x"], num_cells=(16,))
        >>> metrics = model.fit(data, steps=300, seed=0, progress=False)
        >>> metrics["val_mse"] < 0.05
        True
        >>> model(data.exclude("next"))["next", "x"].shape
        torch.Size([512, 1])
    """

    def __init__(
        self,
        *,
        state_keys: Sequence[NestedKey],
        action_key: NestedKey = "action",
        next_key: str = "next",
        num_cells: Sequence[int] = (128, 128),
        activation_class: type[nn.Module] = nn.SiLU,
        scale_key: str | None = None,
    ) -> None:
        if isinstance(state_keys, (str, tuple)) or not state_keys:
            raise ValueError(f"state_keys must be a non-empty list of keys, got {state_keys!r}")
        state_keys = [unravel_key(k) for k in state_keys]
        if len(set(state_keys)) != len(state_keys):
            raise ValueError(f"state_keys has duplicates: {[key_str(k) for k in state_keys]}")
        for name, value in (("next_key", next_key), ("scale_key", scale_key)):
            if value is not None and not isinstance(value, str):
                raise TypeError(f"{name} must be a string, got {value!r}")
        if scale_key == next_key:
            raise ValueError(f"scale_key must differ from next_key, both are {next_key!r}")
        num_cells = list(num_cells)
        if any(not isinstance(n, int) or n < 1 for n in num_cells):
            raise ValueError(f"num_cells must be positive integers, got {num_cells}")
        action_key = unravel_key(action_key)
        if action_key in state_keys:
            raise ValueError(f"action_key {key_str(action_key)!r} is also a state key")
        next_keys = [unravel_key((next_key, k)) for k in state_keys]
        scale_keys = [unravel_key((scale_key, k)) for k in state_keys] if scale_key else []
        super().__init__(
            _ResidualMLP(
                num_cells=num_cells, activation_class=activation_class, noise=bool(scale_key)
            ),
            in_keys=[*state_keys, action_key],
            out_keys=[*next_keys, *scale_keys],
        )
        self.state_keys = state_keys
        self.action_key = action_key
        self.next_keys = next_keys

    def _stats(self, data: TensorDictBase) -> dict[str, torch.Tensor]:
        inputs, delta, states = RunningMoments(), RunningMoments(), RunningMoments()
        for part in chunks(data):
            n = part.batch_size
            s = flatten([part.get(k) for k in self.state_keys], n).double()
            nexts = flatten([part.get(k) for k in self.next_keys], n).double()
            action = part.get(self.action_key).reshape(*n, -1).double()
            inputs.update(torch.cat([s, action], -1))
            delta.update(nexts - s)
            states.update(s)
        return {
            "in_loc": inputs.mean,
            "in_scale": _spread(inputs, inputs),
            "out_loc": delta.mean,
            # A constant delta (a wall, a clamped joint) keeps a scale tied to its state's.
            "out_scale": _spread(delta, states),
        }

    def fit(
        self,
        data: TensorDictBase | ReplayBuffer,
        *,
        steps: int = 3000,
        batch_size: int = 256,
        lr: float = 3e-3,
        val_fraction: float = 0.1,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        logger: Logger | None = None,
        log_interval: int = 100,
        progress: bool = True,
    ) -> dict[str, float]:
        """Builds the network for ``data`` and trains it on the one-step prediction error.

        The error is the mean squared error of the predicted delta ``s' - s`` in units of
        the data's own spread of that delta (per dimension): 1.0 is what predicting the
        average delta scores, whatever the units of the state. Adam with a cosine-annealed
        learning rate; a held-out fraction of the transitions gives the validation error
        (measured on at most :data:`VAL_SAMPLES` of them). Minibatches are gathered from
        ``data`` step by step: a replay buffer on TorchRL's ``LazyMemmapStorage`` is fitted
        without being loaded, and no copy of an in-memory dataset is made.

        Args:
            data: transitions, a TensorDict with batch ``[N]`` or a TorchRL replay buffer
                (read from its storage, untransformed), holding the state keys, the action
                and ``("next", k)`` for each state key.

        Keyword Args:
            steps: gradient steps. batch_size: transitions per step. lr: Adam's initial
                learning rate. val_fraction: the share of transitions held out.
            generator: a ``torch.Generator`` for the initialization, the split and the
                minibatches; or ``seed`` to make one. Either gives bit-for-bit repeatable fits.
            logger: a TorchRL logger (``CSVLogger``, ...): ``dynamics/train_mse`` and
                ``dynamics/val_mse`` every ``log_interval`` steps.
            progress: show a tqdm progress bar.

        Returns:
            ``{"train_mse": ..., "val_mse": ..., "steps": ...}``, the errors of the last
            logged interval.
        """
        check_positive(steps=steps, batch_size=batch_size, lr=lr, log_interval=log_interval)
        if not 0 <= val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        data = transitions(data, [*self.in_keys, *self.next_keys])
        n = data.batch_size[0]
        action = data.get(self.action_key)
        if action.ndim != 2:
            raise ValueError(
                f"data[{key_str(self.action_key)!r}] must have shape [N, a], got "
                f"{tuple(action.shape)}"
            )
        gen = make_generator(generator, seed)
        net: _ResidualMLP = self.module
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(2**62, (), generator=gen)))
            net.build(
                [data.get(k).shape[1:] for k in self.state_keys], action.shape[1], self._stats(data)
            )
        train, val = split_indices(n, val_fraction, gen)
        val = val[:VAL_SAMPLES]

        def batch(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            # Gathered per batch, not precomputed for all N: a memory-mapped dataset stays
            # on disk, one in memory is not copied.
            part = data[idx]
            states = [part.get(k) for k in self.state_keys]
            x = net.normalized_input(states, part.get(self.action_key))
            delta = flatten(
                [part.get(o) - s for o, s in zip(self.next_keys, states, strict=True)], (len(idx),)
            )
            return x, (delta.to(torch.float32) - net.out_loc) / net.out_scale

        def val_mse() -> float:
            # Small chunks: a network's activations over 65,536 rows would take ~100 MB.
            total = 0.0
            for idx in chunks(val, rows=4096):
                x, y = batch(idx)
                total += (net.mlp(x) - y).pow(2).sum().item()
            return total / (len(val) * net.out_loc.numel())

        optim = torch.optim.Adam(net.parameters(), lr=lr)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=steps)
        metrics: dict[str, float] = {}
        running, count = 0.0, 0
        bar = tqdm(range(1, steps + 1), desc="dynamics", disable=not progress)
        for step in bar:
            x, y = batch(train[torch.randint(len(train), (batch_size,), generator=gen)])
            error = (net.mlp(x) - y).pow(2)
            loss = error.mean()
            optim.zero_grad(set_to_none=True)
            if net.log_var is not None:
                log_var = net.log_var(x)
                (loss + (error.detach() * (-log_var).exp() + log_var).mean()).backward()
            else:
                loss.backward()
            optim.step()
            schedule.step()
            running, count = running + loss.item(), count + 1
            if step % log_interval == 0 or step == steps:
                metrics = {"train_mse": running / count, "steps": step}
                if len(val):
                    with torch.no_grad():
                        metrics["val_mse"] = val_mse()
                running, count = 0.0, 0
                bar.set_postfix({k: f"{v:.2e}" for k, v in metrics.items() if k != "steps"})
                if logger is not None:
                    for name, value in metrics.items():
                        if name != "steps":
                            logger.log_scalar(f"dynamics/{name}", value, step=step)
        return metrics


def _spread(values: RunningMoments, like: RunningMoments) -> torch.Tensor:
    """Per-dimension standard deviation, with a floor for constant dimensions.

    The floor is relative (``1e-6`` of the typical magnitude of ``like``), so that it scales
    with the data's units like everything else.
    """
    floor = 1e-6 * like.abs_mean.mean().clamp_min(torch.finfo(torch.float64).tiny)
    return values.std.clamp_min(floor)
