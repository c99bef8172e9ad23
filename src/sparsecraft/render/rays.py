"""Ray containers.

Samples use the packed layout of nerfacc: the samples of all rays are flattened into one dimension S,
with ``ray_indices`` sorted by ray so that each ray's samples form one contiguous segment in front-to-back
order. A ray may own zero samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RayBundle:
    """Rays r(t) = origin + t * direction.

    origins: (R, 3); directions: (R, 3), unit length for t to be a metric distance.
    """

    origins: torch.Tensor
    directions: torch.Tensor

    def __len__(self) -> int:
        return self.origins.shape[0]


@dataclass
class RaySamples:
    """Packed ray segments [t_start, t_end] of ``n_rays`` rays.

    ray_indices: (S,) int64, sorted; t_starts: (S,); t_ends: (S,); n_rays: number of rays R the
    indices refer to (rays without samples included).
    """

    ray_indices: torch.Tensor
    t_starts: torch.Tensor
    t_ends: torch.Tensor
    n_rays: int

    def __len__(self) -> int:
        return self.ray_indices.shape[0]

    @property
    def midpoints(self) -> torch.Tensor:
        """(S,) segment midpoints, where fields are evaluated."""
        return 0.5 * (self.t_starts + self.t_ends)

    @property
    def deltas(self) -> torch.Tensor:
        """(S,) segment lengths."""
        return self.t_ends - self.t_starts

    def directions(self, bundle: RayBundle) -> torch.Tensor:
        """(S, 3) direction of the ray each sample belongs to."""
        return bundle.directions[self.ray_indices]

    def positions(self, bundle: RayBundle) -> torch.Tensor:
        """(S, 3) world positions of the segment midpoints."""
        origins = bundle.origins[self.ray_indices]
        return origins + bundle.directions[self.ray_indices] * self.midpoints[:, None]

    def counts(self) -> torch.Tensor:
        """(R,) int64 number of samples of each ray."""
        return torch.bincount(self.ray_indices, minlength=self.n_rays)

    @staticmethod
    def empty(n_rays: int, device: torch.device, dtype: torch.dtype = torch.float32) -> RaySamples:
        """No samples for ``n_rays`` rays."""
        return RaySamples(
            ray_indices=torch.zeros(0, dtype=torch.long, device=device),
            t_starts=torch.zeros(0, dtype=dtype, device=device),
            t_ends=torch.zeros(0, dtype=dtype, device=device),
            n_rays=n_rays,
        )
