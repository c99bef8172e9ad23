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
    sphere_init_mode: "random" draws the first layer's xyz weights from N(0, 2/h) (SAL / the official
    code); "spread" gives them equal norms along a Fibonacci spiral of directions, which has the same
    expected function but removes the seed-dependent lumps of a random draw (about +-25% of the
    radius at width 64). Either way the output bias is then shifted so that the network's mean value on
    the sphere of radius r is exactly zero (Softplus(beta) adds a small positive offset to ReLU's).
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
        sphere_init_mode: str = "spread",
    ) -> None:
        super().__init__()
        if sphere_init_mode not in SPHERE_INIT_MODES:
            raise ConfigError(
                f"MLP sphere_init_mode must be one of {SPHERE_INIT_MODES}, got {sphere_init_mode!r}"
            )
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
                _sphere_init(linear, is_first, is_last, float(sphere_init), n_xyz_inputs, sphere_init_mode)
            if weight_norm:
                linear = apply_weight_norm(linear)
            layers.append(linear)
            if not is_last:
                layers.append(make_activation(activation, softplus_beta))
        self.layers = nn.Sequential(*layers)
        if sphere_init is not None:
            self._centre_on_sphere(float(sphere_init), n_xyz_inputs)

    @torch.no_grad()
    def _centre_on_sphere(self, radius: float, n_xyz_inputs: int, n_directions: int = 4096) -> None:
        """Shift the output bias so that the mean output on the sphere |xyz| = radius (other inputs 0,
        where the init gives them zero weight) is exactly zero."""
        inputs = torch.zeros(n_directions, self.in_dim)
        inputs[:, :n_xyz_inputs] = radius * fibonacci_directions(n_directions)[:, :n_xyz_inputs]
        mean = self.layers(inputs).mean(dim=0)
        last = self.layers[-1]
        last.bias.sub_(mean)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)

    def forward_leading_rows(self, x: torch.Tensor, n_full: int) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (P, in_dim) -> (all outputs of the first ``n_full`` rows (n_full, out_dim), output channel
        0 of the other rows (P - n_full,)).

        The last layer of the other rows is a matrix-vector product: where only channel 0 is needed
        (the SDF at finite-difference offsets, six rows of every seven) the full last layer was a
        (P, hidden) x (hidden, out) product whose other columns were thrown away.
        """
        hidden = self.layers[:-1](x)
        last = self.layers[-1]
        weight, bias = last.weight, last.bias  # computed once: with weight norm each read is g v / |v|
        full = nn.functional.linear(hidden[:n_full], weight, bias)
        channel_0 = hidden[n_full:] @ weight[0] + bias[0]
        return full, channel_0


def _kaiming_init(linear: nn.Linear) -> None:
    nn.init.kaiming_uniform_(linear.weight, nonlinearity="relu")
    nn.init.zeros_(linear.bias)


SPHERE_INIT_MODES = ("spread", "random")


def fibonacci_directions(count: int) -> torch.Tensor:
    """count nearly uniformly spread unit vectors (count, 3) on a Fibonacci spiral."""
    index = torch.arange(count, dtype=torch.float64) + 0.5
    polar = torch.arccos(1.0 - 2.0 * index / count)
    azimuth = math.pi * (1.0 + math.sqrt(5.0)) * index
    return torch.stack(
        [torch.cos(azimuth) * torch.sin(polar), torch.sin(azimuth) * torch.sin(polar), torch.cos(polar)],
        dim=-1,
    ).float()


def _sphere_init(
    linear: nn.Linear, is_first: bool, is_last: bool, radius: float, n_xyz_inputs: int, mode: str = "random"
) -> None:
    fan_in, fan_out = linear.in_features, linear.out_features
    with torch.no_grad():
        if is_last:
            nn.init.normal_(linear.weight, mean=math.sqrt(math.pi) / math.sqrt(fan_in), std=1e-4)
            nn.init.constant_(linear.bias, -radius)
        elif is_first:
            nn.init.zeros_(linear.bias)
            nn.init.zeros_(linear.weight)
            std = math.sqrt(2) / math.sqrt(fan_out)
            if mode == "spread" and n_xyz_inputs == 3:
                # Equal norms: the RMS norm of a random N(0, std^2 I_3) row, along spread directions.
                linear.weight[:, :3] = fibonacci_directions(fan_out) * std * math.sqrt(3.0)
            else:
                nn.init.normal_(linear.weight[:, :n_xyz_inputs], mean=0.0, std=std)
        else:
            nn.init.zeros_(linear.bias)
            nn.init.normal_(linear.weight, mean=0.0, std=math.sqrt(2) / math.sqrt(fan_out))
