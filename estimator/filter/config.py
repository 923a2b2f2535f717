"""Options of the tag filter and the result of one update."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator import lie
from estimator.imu import ImuNoise
from estimator.stats import chi2_ppf

__all__ = ["MODES", "JOINT_MODES", "CONSIDER", "PROPAGATIONS", "FilterConfig", "UpdateResult"]

MODES = ("tie", "ekf", "schmidt", "augmented")
#: Modes whose state is augmented with per-tag installation errors (docs/schmidt.md).
JOINT_MODES = ("schmidt", "augmented")
#: What a tag's consider state is in "schmidt" (FilterConfig.consider).
CONSIDER = ("corners", "pose")
#: Propagation models (FilterConfig.propagation, estimator.filter.propagation).
PROPAGATIONS = ("twist", "twist-bias", "imu")


@dataclass
class FilterConfig:
    """Filter options. ``mode``: "tie" (TIE-EKF) or "ekf" (Sigma_tau = 0); ``sigma_px``: pixel
    noise std of a corner (ideal pixels); ``gate_prob``: chi-square probability of the
    per-tag innovation gate (8 dof); ``min_depth``: a tag with a corner closer than this (m)
    in front of the camera, or behind it, is not used. "schmidt" / "augmented": the consider /
    fully augmented filters of docs/schmidt.md; ``max_tags``: how many tag errors their state
    holds at most (least recently seen tags are marginalised out first). ``nis``: compute the
    per-tag NIS of :class:`UpdateResult` also when not gating (False: NaN there, a faster update
    for batch runs that do not look at it, such as the Monte Carlo; with gating it is computed).
    ``Sigma_mount`` (6, 6), "schmidt" only: prior covariance of the camera-mount error e_m,
    ``T_cv_true = exp(e_m^) T_cv`` (left perturbation in the camera frame, [rho; phi]), carried
    as one more consider state (docs/schmidt.md). None (default): no mount state, the filter
    assumes a perfect mount; zeros: the state is there with zero covariance,
    which gives the same numbers. ``consider``, "schmidt" only: what each tag's consider state
    is. "corners" (default): the world displacements of its four corners (12 per tag), with
    the mean and covariance of the exact exp(eps^) p - p (:func:`corner_displacement_moments`);
    "pose": eps_tau itself (6 per tag), the first-order model of eq. [18b]. At 5 deg the
    second-order pull of the corners toward the centre of rotation (0.4 % of the tag's size
    for a turn about its centre) is a bias the first-order filter has no variance for and
    grows over-confident about (docs/schmidt.md, "Why corners").

    ``propagation`` (:data:`PROPAGATIONS`, :mod:`estimator.filter.propagation`): "twist"
    predicts with the body twist as given (white noise ``Sigma_w``); "twist-bias" also carries
    the velocity input's error b as a state, b_true_velocity = v_input - b in the autopilot's
    local (NED) frame, a first-order Gauss-Markov process with time constant
    ``velocity_bias_tau_s`` (s) and stationary standard deviation ``velocity_bias_sigma``
    (m/s per axis); ``R_ned_map`` (3, 3), the map -> NED rotation that frame needs (None:
    the ENU default of docs/conventions.md). "imu" propagates with the IMU's specific force and
    rate (``TagEKF.predict_imu``) and estimates velocity, gyro and accelerometer biases and the
    camera-IMU time offset; ``imu`` (:class:`estimator.imu.ImuNoise`, None: the ICM-42688-P
    defaults) its noise and priors."""

    mode: str = "tie"
    sigma_px: float = 1.0
    gate_prob: float = 0.999
    gating: bool = True
    min_depth: float = 0.05
    max_tags: int = 8
    nis: bool = True
    Sigma_mount: np.ndarray | None = None
    consider: str = "corners"
    propagation: str = "twist"
    velocity_bias_tau_s: float = 20.0
    velocity_bias_sigma: float = 1.0
    R_ned_map: np.ndarray | None = None
    imu: ImuNoise | None = None

    def __post_init__(self):
        if self.imu is not None and not isinstance(self.imu, ImuNoise):
            raise ValueError(f"FilterConfig.imu: must be an estimator.imu.ImuNoise, got {type(self.imu).__name__}")
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"FilterConfig.propagation: unknown {self.propagation!r}; expected one of "
                             f"{', '.join(PROPAGATIONS)}")
        if not (np.isfinite(self.velocity_bias_tau_s) and self.velocity_bias_tau_s > 0):
            raise ValueError(f"FilterConfig.velocity_bias_tau_s: must be > 0 s, got {self.velocity_bias_tau_s}")
        if not (np.isfinite(self.velocity_bias_sigma) and self.velocity_bias_sigma > 0):
            raise ValueError(f"FilterConfig.velocity_bias_sigma: must be > 0 m/s, got {self.velocity_bias_sigma}")
        if self.R_ned_map is not None:
            R = lie.check_rotation(self.R_ned_map, "FilterConfig.R_ned_map").copy()
            R.setflags(write=False)
            self.R_ned_map = R
        if self.mode not in MODES:
            raise ValueError(f"FilterConfig.mode: unknown mode {self.mode!r}; expected one of {', '.join(MODES)}")
        if isinstance(self.max_tags, bool) or not isinstance(self.max_tags, (int, np.integer)) or self.max_tags < 1:
            raise ValueError(f"FilterConfig.max_tags: must be an integer >= 1, got {self.max_tags!r}")
        if not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ValueError(f"FilterConfig.sigma_px: must be > 0, got {self.sigma_px}")
        if not 0.0 < self.gate_prob < 1.0:
            raise ValueError(f"FilterConfig.gate_prob: must be in (0, 1), got {self.gate_prob}")
        if not self.min_depth >= 0:
            raise ValueError(f"FilterConfig.min_depth: must be >= 0, got {self.min_depth}")
        if self.consider not in CONSIDER:
            raise ValueError(f"FilterConfig.consider: unknown {self.consider!r}; expected one of {', '.join(CONSIDER)}")
        if self.Sigma_mount is not None:
            if self.mode != "schmidt":
                raise ValueError(f"FilterConfig.Sigma_mount: the mount consider state is for mode 'schmidt' only, "
                                 f"got mode {self.mode!r}")
            S = np.array(self.Sigma_mount, dtype=float)
            if S.shape != (6, 6) or not np.all(np.isfinite(S)):
                raise ValueError(f"FilterConfig.Sigma_mount: must be a finite (6, 6) covariance, got shape {S.shape}")
            if np.abs(S - S.T).max() > 1e-12 * max(np.abs(S).max(), 1e-300):
                raise ValueError("FilterConfig.Sigma_mount: not symmetric")
            if np.linalg.eigvalsh(S).min() < -1e-12 * max(np.abs(S).max(), 1e-300):
                raise ValueError("FilterConfig.Sigma_mount: not positive semi-definite")
            S.setflags(write=False)
            self.Sigma_mount = S

    @property
    def gate(self) -> float:
        return chi2_ppf(self.gate_prob, 8)


@dataclass
class UpdateResult:
    """What one update did, per filter b and tag j: ``used`` (fed to the filter), ``gated``
    (dropped by the chi-square gate), ``behind`` (a corner behind/too close to the camera at
    the prior, dropped), ``nis`` (normalized innovation squared of the tag, NaN if not
    evaluated); ``n_unknown``: detections of ids not in the map (ignored);
    ``n_duplicate``: ids detected twice in one frame (both ignored); ``initialized``: this
    call initialized the filter from PnP."""

    used: np.ndarray
    gated: np.ndarray
    nis: np.ndarray
    behind: np.ndarray | None = None
    n_unknown: int = 0
    n_duplicate: int = 0
    initialized: bool = False
    ids: list = field(default_factory=list)
