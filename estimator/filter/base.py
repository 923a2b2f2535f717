"""The TIE-EKF's state and what every update shares (``FilterBase``): the layout, the mean
pose and the covariance, initialisation, the tag map's arrays, the viewpoint of the camera in
use and the application of a correction. See :mod:`estimator.filter.tagekf`."""
from __future__ import annotations

import contextlib

import numpy as np

from estimator import lie
from estimator.camera import Camera
from estimator.filter.config import JOINT_MODES, FilterConfig
from estimator.filter.propagation import make_propagation
from estimator.filter.state import StateLayout
from estimator.linalg import sym
from estimator.tagmap import TagMap, tag_corners


_EYE6 = np.eye(6)
#: Smallest batch for the entry-wise (vectorised over the batch) update paths; below it the
#: np.linalg per-matrix path is faster (tools/bench_filter.py: single vs batched).
FAST_MIN_BATCH = 8


class FilterBase:
    """The state of B independent TIE-EKFs (see :class:`estimator.filter.tagekf.TagEKF`)."""

    def __init__(self, camera: Camera, tagmap: TagMap, T_cv, config: FilterConfig | None = None,
                 batch: int = 1):
        if int(batch) < 1:
            raise ValueError(f"TagEKF: batch must be >= 1, got {batch}")
        self.camera = camera
        self.tagmap = tagmap
        self.T_cv = lie.check_transform(T_cv, "T_cv").copy()
        self.config = config if config is not None else FilterConfig()
        self.batch = int(batch)
        self._gate = self.config.gate
        self.joint = self.config.mode in JOINT_MODES
        self.propagation = make_propagation(self.config)
        # A slot holds eps_tau (6) or, in "schmidt" with consider="corners", the world
        # displacements of the tag's four corners (12).
        self.corners = self.joint and self.config.mode == "schmidt" and self.config.consider == "corners"
        self.has_mount = self.joint and self.config.Sigma_mount is not None
        # Fixed-size state per filter (estimator.filter.state); empty slots hold zero
        # rows/columns, so every filter of the batch runs the same array code.
        self.layout = StateLayout(n_bias=self.propagation.n_states,
                                  n_slots=max(1, min(int(self.config.max_tags), len(tagmap))) if self.joint else 0,
                                  slot_dim=12 if self.corners else 6, n_mount=6 if self.has_mount else 0)
        D = self.layout.dim
        self.P_joint = np.broadcast_to(np.eye(D), (self.batch, D, D)).copy()
        self.bias = self.propagation.initial(self.batch)[0]
        if self.joint:
            self.n_slots = self.layout.n_slots
            self.slot_dim = self.layout.slot_dim
            self.mount_index = self.layout.mount_index
            # d y / d e_m = G Ad(T_cv)^-1, since exp(e_m^) T_cv = T_cv exp((Ad(T_cv)^-1 e_m)^)
            self._Ad_vc = lie.adjoint(lie.se3_inverse(self.T_cv))                     # see mount_jacobian
            self.P_joint[:] = 0.0
            self.slot_ids = np.full((self.batch, self.n_slots), -1, dtype=np.int64)
            self.slot_seen = np.zeros((self.batch, self.n_slots), dtype=np.int64)
            # Tag mean poses exp(eps_hat^) T_bar_it per slot (stay T_bar_it in "schmidt").
            self.T_it_hat = np.broadcast_to(np.eye(4), (self.batch, self.n_slots, 4, 4)).copy()
            self.n_marginalised = 0
            self.step_count = 0
        self.T_vi = np.broadcast_to(np.eye(4), (self.batch, 4, 4)).copy()
        self.initialized = False
        # counters of survived faults, for status reporting
        self.n_resets = 0
        self.n_updates = 0
        self.n_gated = 0
        self.n_unknown = 0
        self.n_behind = 0
        self._cache: dict[tuple, tuple] = {}
        self._moments: dict[int, tuple] = {}
        self._capture: tuple | None = None   # (u, t_d index, consider, var) while an update runs at capture time

    # ------------------------------------------------------------------ state
    @property
    def P(self) -> np.ndarray:
        """Pose covariance (B, 6, 6) of dxi: a view of the pose block of ``P_joint``."""
        return self.P_joint[:, :6, :6]

    @P.setter
    def P(self, value) -> None:
        self.P_joint[:, :6, :6] = value

    @property
    def n_est(self) -> int:
        """Estimated states (pose and propagation states); the consider part follows."""
        return self.layout.n_est

    def bias_state(self, b: int = 0) -> dict | None:
        """The propagation model's state of filter ``b``: ``dict(b (n,), Sigma_b (n, n),
        P_pb (6, n))``: for "twist-bias" the velocity input's error in local NED (m/s, n = 3),
        for "imu" [v; b_g; b_a; t_d] (n = 10; named in ``propagation.nav_state``); None for
        "twist"."""
        if not self.layout.n_bias:
            return None
        s = self.layout.bias
        return dict(b=self.bias[b].copy(), Sigma_b=self.P_joint[b, s, s].copy(), P_pb=self.P_joint[b, :6, s].copy())

    def initialize(self, T_vi, P) -> None:
        """Set the state: T_vi (B, 4, 4) or (4, 4), P (B, 6, 6) or (6, 6). In the joint modes
        the tag errors leave the state (they re-enter at their prior when next seen); the mount
        error (``Sigma_mount``) and the propagation model's states are reset to their priors,
        uncorrelated with the pose."""
        T = lie.check_transform(T_vi, "T_vi")
        Pm = np.asarray(P, dtype=float)
        if Pm.shape[-2:] != (6, 6) or Pm.ndim not in (2, 3) or not np.all(np.isfinite(Pm)):
            raise ValueError(f"initialize: P must be finite (6, 6) or (B, 6, 6), got shape {Pm.shape}")
        if T.ndim not in (2, 3) or (T.ndim == 3 and T.shape[0] != self.batch) or (
                Pm.ndim == 3 and Pm.shape[0] != self.batch):
            raise ValueError(f"initialize: expected leading batch {self.batch}, got T_vi {T.shape}, P {Pm.shape}")
        if np.abs(Pm - np.swapaxes(Pm, -1, -2)).max() > 1e-9 * max(np.abs(Pm).max(), 1e-300):
            raise ValueError("initialize: P is not symmetric")
        self.T_vi = np.broadcast_to(T, (self.batch, 4, 4)).copy()
        self.P_joint = np.zeros_like(self.P_joint)
        if self.layout.n_bias:
            self.bias, Sb = self.propagation.initial(self.batch)
            s = self.layout.bias
            self.P_joint[:, s, s] = Sb
        if self.joint:
            self.slot_ids[:] = -1
            self.slot_seen[:] = 0
            self.T_it_hat[:] = np.eye(4)
            if self.has_mount:
                m = self.mount_index
                self.P_joint[:, m:, m:] = self.config.Sigma_mount      # P_mm = prior, P_pm = 0
        self.P = np.broadcast_to(sym(Pm), (self.batch, 6, 6)).copy()
        self.initialized = True
        self.n_resets += 1


    def _shift_pose_error(self, u, c: int) -> None:
        """P <- B P B^T for the change of variables dxi' = dxi + u x_c (B = 1 + e_pose u^T e_c^T)."""
        Pj = self.P_joint
        Pj[:, :6, :] += u[:, :, None] * Pj[:, c:c + 1, :]
        Pj[:, :, :6] += Pj[:, :, c:c + 1] * u[:, None, :]

    # ------------------------------------------------------------------ update
    def _check_known(self, ids) -> None:
        missing = [i for i in ids if i not in self.tagmap]
        if missing:
            raise ValueError(f"update: tag id {missing[0]} is not in the tag map {self.tagmap.name!r}")

    def _tag_arrays(self, ids: tuple):
        """Map-frame corners (M, 4, 3) and Sigma_tau (M, 6, 6) of ``ids``, cached."""
        hit = self._cache.get(ids)
        if hit is None:
            self._check_known(ids)
            T_it, Sigma, sizes = self.tagmap.arrays(ids)
            P = tag_corners(1.0)[None] * sizes[:, None, None]
            p_map = np.einsum("mij,mnj->mni", T_it[:, :3, :3], P) + T_it[:, None, :3, 3]
            # Sigma_tau = L L^T (eigen-factor: PSD, possibly singular as in eq. [15])
            lam, V = np.linalg.eigh(Sigma)
            L_tau = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]
            # The fast update only needs the r columns of L with non-zero eigenvalues (eigh sorts
            # them ascending): r = 3 at the paper's single/all levels, 6 in the extreme case.
            tol = 1e-12 * max(float(lam.max()), 1e-300)
            r = int((lam > tol).sum(-1).max()) if lam.size else 0
            L_r = np.ascontiguousarray(L_tau[..., 6 - r:])
            hit = (p_map, L_tau, bool(np.any(Sigma != 0)), p_map.reshape(-1, 3), L_r)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[ids] = hit
        return hit

    @contextlib.contextmanager
    def viewpoint(self, camera: Camera | None = None, T_cv=None):
        """Within the block, measurements are those of ``camera`` mounted at ``T_cv`` (None: the
        filter's own): a vehicle with several cameras runs one filter and updates it with each
        camera's frames. The mount consider state (``Sigma_mount``) is the filter's own
        camera's, so another mount is refused while it is carried."""
        if camera is None and T_cv is None:
            yield
            return
        saved = self.camera, self.T_cv, getattr(self, "_Ad_vc", None)
        T = saved[1] if T_cv is None else lie.check_transform(T_cv, "T_cv")
        if self.has_mount and not np.array_equal(T, saved[1]):
            raise ValueError("update: the mount consider state (FilterConfig.Sigma_mount) is this filter's "
                             "camera's; an update through another mount would be charged to it")
        self.camera = saved[0] if camera is None else camera
        self.T_cv = T
        if self.joint:
            self._Ad_vc = lie.adjoint(lie.se3_inverse(T))
        try:
            yield
        finally:
            self.camera, self.T_cv = saved[0], saved[1]
            if self.joint and saved[2] is not None:
                self._Ad_vc = saved[2]

    def _apply_correction(self, dx, T) -> None:
        """Move the estimated states by the correction dx (B, >= n_est): the pose
        T <- exp(dxi^) T (the left perturbation) and the propagation states additively.
        After an update in capture-time coordinates (:meth:`update`), dx and the posterior
        ``P_joint`` are first mapped back to the state's time."""
        if self._capture is not None:
            u, c, consider, var_c = self._capture
            self._capture = None
            dx = dx.copy()
            # a consider t_d (Schmidt): the optimal update's other rows are the Schmidt gain's;
            # its own mean and variance go back to the prior
            dx[consider, c] = 0.0
            self.P_joint[consider, c, c] = var_c[consider]
            dx[:, :6] -= u * dx[:, c:c + 1]
            self._shift_pose_error(-u, c)
        self.T_vi = lie.se3_exp_adjoint(dx[:, :6], with_adjoint=False)[0] @ T
        if self.layout.n_bias:
            self.bias = self.bias + dx[:, self.layout.bias]

