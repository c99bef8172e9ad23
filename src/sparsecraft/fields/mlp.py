"""Plain fully connected networks with the geometric (sphere) initialisation of SAL / IDR / NeuS.

The sphere init (method brief, section 1.1) makes an SDF network start as the SDF of a sphere:
with inputs ``[xyz (3), other features]`` and radius ``r``,

- first layer: bias 0, weights on the xyz inputs ~ N(0, sqrt(2)/sqrt(out)), weights on the other inputs 0;
- hidden layers: bias 0, weights ~ N(0, sqrt(2)/sqrt(out));
- last layer: bias -r, weights ~ N(sqrt(pi)/sqrt(in), 1e-4),

so that for a (near-)ReLU activation the output is close to ``|xyz| - r``: E[relu(w.x)] is
sigma |x| / sqrt(2 pi) with sigma = sqrt(2/h), and h last-layer weights of sqrt(pi/h) turn that into |x|.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm as apply_weight_norm

from sparsecraft.errors import ConfigError

ACTIVATIONS = ("relu", "softplus")


def make_activation(name: str | nn.Module, softplus_beta: float = 100.0) -> nn.Module:
    """Hidden-layer activation by name ('relu' | 'softplus') or passed through when already a module."""
    if isinstance(name, nn.Module):
        return name
    key = str(name).lower()
    if key == "relu":
        return nn.ReLU()
    if key == "softplus":
        return nn.Softplus(beta=softplus_beta)
    raise ConfigError(f"MLP activation must be one of {ACTIVATIONS}, got {name!r}")


class MLP(nn.Module):
    """Linear(in -> h) act [Linear(h -> h) act] * (n_hidden_layers - 1) Linear(h -> out).

    forward(x: (P, in_dim)) -> (P, out_dim). No output activation.

    sphere_init: radius r of the sphere the network starts as (geometric init on the first
    ``n_xyz_inputs`` inputs), or None for Kaiming-uniform weights and zero biases.
    weight_norm: reparametrise every linear layer as g * v / |v| (applied after the init, so the initial
    function is unchanged).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dim: int = 64,
        n_hidden_layers: int = 1,
        activation: str | nn.Module = "relu",
        weight_norm: bool = False,
        sphere_init: float | None = None,
        softplus_beta: float = 100.0,
        n_xyz_inputs: int = 3,
    ) -> None:
        super().__init__()
        if n_hidden_layers < 1:
            raise ConfigError(f"MLP n_hidden_layers must be >= 1, got {n_hidden_layers}")
        if in_dim < 1 or out_dim < 1 or hidden_dim < 1:
            raise ConfigError(
                f"MLP dims must be positive, got in={in_dim}, out={out_dim}, hidden={hidden_dim}"
            )
        if sphere_init is not None and not 0 < n_xyz_inputs <= in_dim:
            raise ConfigError(
                f"MLP sphere_init needs 1..in_dim leading xyz inputs, got n_xyz_inputs={n_xyz_inputs}"
            )
        self.in_dim = in_dim
        self.out_dim = out_dim
        dims = [in_dim] + [hidden_dim] * n_hidden_layers + [out_dim]
        layers: list[nn.Module] = []
        n_linear = len(dims) - 1
        for index in range(n_linear):
            linear = nn.Linear(dims[index], dims[index + 1])
            is_first, is_last = index == 0, index == n_linear - 1
            if sphere_init is None:
                _kaiming_init(linear)
            else:
                _sphere_init(linear, is_first, is_last, float(sphere_init), n_xyz_inputs)
            if weight_norm:
                linear = apply_weight_norm(linear)
            layers.append(linear)
            if not is_last:
                layers.append(make_activation(activation, softplus_beta))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def _kaiming_init(linear: nn.Linear) -> None:
    nn.init.kaiming_uniform_(linear.weight, nonlinearity="relu")
    nn.init.zeros_(linear.bias)


def _sphere_init(linear: nn.Linear, is_first: bool, is_last: bool, radius: float, n_xyz_inputs: int) -> None:
    fan_in, fan_out = linear.in_features, linear.out_features
    with torch.no_grad():
        if is_last:
            nn.init.normal_(linear.weight, mean=math.sqrt(math.pi) / math.sqrt(fan_in), std=1e-4)
            nn.init.constant_(linear.bias, -radius)
        elif is_first:
            nn.init.zeros_(linear.bias)
            nn.init.zeros_(linear.weight)
            nn.init.normal_(linear.weight[:, :n_xyz_inputs], mean=0.0, std=math.sqrt(2) / math.sqrt(fan_out))
        else:
            nn.init.zeros_(linear.bias)
            nn.init.normal_(linear.weight, mean=0.0, std=math.sqrt(2) / math.sqrt(fan_out))
