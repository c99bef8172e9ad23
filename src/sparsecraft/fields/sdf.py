"""The SDF field f_theta: progressive hash grid + small MLP, with finite-difference or autograd normals.

Method brief section 1.1. A scene point p in [-R, R]^3 is encoded as ``[p / R, hash(p / 2R + 1/2)]``
(3 + L*F inputs); the MLP returns ``feature_dim`` channels, channel 0 being the SDF.

Units: the network works in the normalised frame p / R, where the sphere init gives out[0] = |p/R| - r.
``sdf`` is returned in scene units, ``R * out[0]``, so that |grad sdf| = 1 is the eikonal condition in the
frame where the FD offsets and ray steps live (identical to the official code for R = 1, the DTU setting).
The geometry feature keeps the raw channels: ``concat(out[0:feature_dim], p / R)``.
"""

from __future__ import annotations

import torch
from torch import nn

from sparsecraft.errors import ConfigError
from sparsecraft.fields.hash_grid import progressive_active_levels, progressive_fd_eps
from sparsecraft.fields.mlp import MLP
from sparsecraft.fields.tcnn_backend import make_hash_grid

GRADIENT_MODES = ("finite_difference", "autograd")


class SDFField(nn.Module):
    """Neural SDF on the cube [-R, R]^3.

    forward(points: (P, 3)) -> (sdf (P,), feature (P, feature_dim + 3)).

    Gradients (``sdf_gradient_feature``):
    - 'finite_difference': central differences with +-eps per axis in scene units; the 6 offset points
      are clamped to [-R, R] and evaluated with the centre in one batched call; each component is divided
      by the actual (clamped) spacing, which is 2 eps inside the cube and one-sided at its faces.
      ``eps`` defaults to the ``fd_eps`` buffer (set it from the progressive schedule).
    - 'autograd': d sdf / d p by autograd. The graph is kept (create_graph=True) when the module is in
      training mode and grad mode is on, so an eikonal loss on the gradient reaches the parameters;
      otherwise the results are detached.
    """

    def __init__(
        self,
        radius: float = 1.0,
        backend: str = "torch",
        hidden_dim: int = 64,
        n_hidden_layers: int = 1,
        feature_dim: int = 13,
        sphere_init_radius: float | None = 0.5,
        sphere_init_mode: str = "spread",
        weight_norm: bool = True,
        activation: str = "softplus",
        softplus_beta: float = 100.0,
        include_xyz: bool = True,
        gradient_mode: str = "finite_difference",
        fd_eps: float | None = None,
        active_levels: int | None = None,
        device: torch.device | str | None = None,
        tcnn_dtype: str | None = "float32",
        **layout: int,
    ) -> None:
        """layout: the hash grid's :class:`~sparsecraft.fields.hash_grid.HashGridLayout` fields by name
        (n_levels, ..., finest_resolution; the DTU grid by default)."""
        super().__init__()
        if radius <= 0:
            raise ConfigError(f"SDFField radius must be positive, got {radius}")
        if gradient_mode not in GRADIENT_MODES:
            raise ConfigError(
                f"SDFField gradient_mode must be one of {GRADIENT_MODES}, got {gradient_mode!r}"
            )
        if feature_dim < 1:
            raise ConfigError(f"SDFField feature_dim must be >= 1 (channel 0 is the SDF), got {feature_dim}")
        if sphere_init_radius is not None and not include_xyz:
            raise ConfigError("SDFField sphere_init_radius needs include_xyz=true (the init acts on xyz)")
        self.radius = float(radius)
        self.include_xyz = bool(include_xyz)
        self.gradient_mode = gradient_mode
        self.feature_dim = int(feature_dim)
        self.output_feature_dim = self.feature_dim + 3
        self.encoding = make_hash_grid(
            backend, device, active_levels=active_levels, tcnn_dtype=tcnn_dtype, **layout
        )
        mlp_in = self.encoding.output_dim + (3 if self.include_xyz else 0)
        self.mlp = MLP(
            mlp_in,
            self.feature_dim,
            hidden_dim=hidden_dim,
            n_hidden_layers=n_hidden_layers,
            activation=activation,
            weight_norm=weight_norm,
            sphere_init=sphere_init_radius,
            sphere_init_mode=sphere_init_mode,
            softplus_beta=softplus_beta,
            n_xyz_inputs=3,
        )
        initial_eps = self.progressive_fd_eps() if fd_eps is None else float(fd_eps)
        self.register_buffer("fd_eps_value", torch.tensor(initial_eps, dtype=torch.float32))

    # Progressive state -------------------------------------------------------------------------------

    @property
    def fd_eps(self) -> float:
        """Finite-difference step in scene units (a buffer, so it is saved with checkpoints)."""
        return float(self.fd_eps_value)

    @fd_eps.setter
    def fd_eps(self, value: float) -> None:
        if not value > 0:
            raise ConfigError(f"SDFField fd_eps must be positive, got {value}")
        self.fd_eps_value.fill_(float(value))

    def set_active_levels(self, n: int) -> None:
        self.encoding.set_active_levels(n)

    def set_progressive_step(
        self,
        step: int,
        update_steps: int,
        start_level: int = 1,
        start_step: int = 0,
        update_fd_eps: bool = True,
    ) -> tuple[int, float]:
        """Apply the progressive schedule (method brief section 3) at ``step``: active levels and, unless
        ``update_fd_eps`` is false, the matching FD step. Returns (active levels, fd_eps)."""
        levels = progressive_active_levels(
            step, start_level, start_step, update_steps=update_steps, n_levels=self.encoding.n_levels
        )
        self.set_active_levels(levels)
        if update_fd_eps:
            self.fd_eps = self.progressive_fd_eps(levels)
        return levels, self.fd_eps

    def progressive_fd_eps(self, active_levels: int | None = None) -> float:
        """2R / (base * s^(L-1)) for L active levels (default: the grid's current count)."""
        levels = self.encoding.n_active_levels if active_levels is None else active_levels
        return progressive_fd_eps(
            max(int(levels), 1), self.encoding.base_resolution, self.encoding.per_level_scale, self.radius
        )

    # Evaluation ---------------------------------------------------------------------------------------

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points: (P, 3) scene frame -> (sdf (P,) in scene units, feature (P, feature_dim + 3))."""
        mlp_input, normalised = self._mlp_input(points)
        out = self.mlp(mlp_input)
        return self.radius * out[:, 0], torch.cat([out, normalised], dim=-1)

    def _mlp_input(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points: (P, 3) -> (MLP input (P, 3 + L*F or L*F), points / R (P, 3))."""
        normalised = points / self.radius  # [-1, 1]
        # The grid is only defined on [0, 1]^3; the xyz channel carries the position outside the cube.
        grid_input = (0.5 * normalised + 0.5).clamp(0.0, 1.0)
        encoded = self.encoding(grid_input).to(points.dtype)
        mlp_input = torch.cat([normalised, encoded], dim=-1) if self.include_xyz else encoded
        return mlp_input, normalised

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """points: (P, 3) -> sdf (P,), without the feature channels (occupancy updates, mesh export)."""
        mlp_input, _ = self._mlp_input(points)
        return self.radius * self.mlp.forward_leading_rows(mlp_input, 0)[1]

    def sdf_gradient_feature(
        self, points: torch.Tensor, fd_eps: float | None = None, create_graph: bool | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points: (P, 3) -> (sdf (P,), gradient (P, 3), feature (P, feature_dim + 3)).

        fd_eps overrides the buffer for this call (finite differences only). create_graph (autograd
        only) defaults to ``self.training and torch.is_grad_enabled()``.
        """
        if self.gradient_mode == "autograd":
            return self._autograd_gradient(points, create_graph)
        return self._finite_difference_gradient(points, fd_eps)

    def _finite_difference_gradient(
        self, points: torch.Tensor, fd_eps: float | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n_points = points.shape[0]
        if fd_eps is None:
            eps = self.fd_eps_value.to(points.dtype)
        else:
            if not fd_eps > 0:
                raise ConfigError(f"SDFField fd_eps must be positive, got {fd_eps}")
            eps = torch.tensor(float(fd_eps), dtype=points.dtype, device=points.device)
        axis_steps = torch.eye(3, dtype=points.dtype, device=points.device) * eps
        steps = torch.cat([axis_steps, -axis_steps], dim=0)  # (6, 3): +x +y +z -x -y -z
        offset_points = (points[None, :, :] + steps[:, None, :]).clamp(-self.radius, self.radius)  # (6, P, 3)
        batch = torch.cat([points, offset_points.reshape(-1, 3)], dim=0)  # (7P, 3)
        # Only the centres need the feature channels; the 6 offsets need the SDF alone.
        mlp_input, normalised_all = self._mlp_input(batch)
        out, offset_channel_0 = self.mlp.forward_leading_rows(mlp_input, n_points)
        sdf = self.radius * out[:, 0]
        feature = torch.cat([out, normalised_all[:n_points]], dim=-1)
        offset_sdf = (self.radius * offset_channel_0).reshape(2, 3, n_points)  # (sign, axis, P)
        axis_coordinates = offset_points.reshape(2, 3, n_points, 3).diagonal(dim1=1, dim2=3)  # (2, P, 3)
        spacing = (axis_coordinates[0] - axis_coordinates[1]).clamp_min(1e-12)  # (P, 3)
        gradient = (offset_sdf[0] - offset_sdf[1]).t() / spacing
        return sdf, gradient, feature

    def _autograd_gradient(
        self, points: torch.Tensor, create_graph: bool | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outer_grad_enabled = torch.is_grad_enabled()
        if create_graph is None:
            create_graph = self.training and outer_grad_enabled
        with torch.enable_grad():
            query = points if points.requires_grad else points.detach().requires_grad_(True)
            sdf, feature = self.forward(query)
            (gradient,) = torch.autograd.grad(
                sdf, query, grad_outputs=torch.ones_like(sdf), create_graph=create_graph
            )
        if not (create_graph and outer_grad_enabled):
            if not outer_grad_enabled:
                sdf, feature = sdf.detach(), feature.detach()
            gradient = gradient.detach()
        return sdf, gradient, feature
