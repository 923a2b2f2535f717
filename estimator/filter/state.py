"""The filter's one error-state layout.

Every filter (all modes, all propagation models) carries one covariance ``P_joint`` (B, D, D)
over the error state

    x = [dxi (6); b (n_bias); s_1 .. s_N (slot_dim each); e_m (0 or 6)]

with dxi the pose's left perturbation in the vehicle frame ([rho; phi], docs/conventions.md),
b the propagation model's own states (:mod:`estimator.filter.propagation`: none for "twist",
the velocity input's error for "twist-bias", [v; b_g; b_a; t_d] (10) for "imu"), s_j the consider (Schmidt) or estimated
(augmented) error of the tag in slot j, and e_m the camera-mount consider state. The pose and
b are estimated; what follows them is the consider part in "schmidt". With "tie" / "ekf" and
"twist" D = 6 and ``P_joint`` is the pose covariance itself. As in OpenVINS' ``State`` /
``StateHelper`` (ov_msckf/src/state), the layout is one index map used by the propagation and
every update, rather than per-update bookkeeping.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["StateLayout"]


@dataclass(frozen=True)
class StateLayout:
    """Index map of the error state: ``n_bias`` propagation states after the pose, ``n_slots``
    tag slots of ``slot_dim`` each, ``n_mount`` (0 or 6) mount states at the end."""

    n_bias: int = 0
    n_slots: int = 0
    slot_dim: int = 6
    n_mount: int = 0

    @property
    def n_est(self) -> int:
        """Number of estimated (never consider) states: pose and propagation states."""
        return 6 + self.n_bias

    @property
    def bias(self) -> slice:
        return slice(6, 6 + self.n_bias)

    @property
    def slot0(self) -> int:
        """Index of the first tag slot."""
        return self.n_est

    @property
    def mount_index(self) -> int:
        return self.slot0 + self.slot_dim * self.n_slots

    @property
    def dim(self) -> int:
        return self.mount_index + self.n_mount

    def slot_columns(self, slot) -> np.ndarray:
        """State indices (..., slot_dim) of tag slot(s) ``slot`` (int array)."""
        return self.slot0 + self.slot_dim * np.asarray(slot)[..., None] + np.arange(self.slot_dim)
