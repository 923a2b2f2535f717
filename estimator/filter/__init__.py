"""The tag filter: one error-state layout (:mod:`.state`), pluggable propagation models
(:mod:`.propagation`), the corner measurement model (:mod:`.measurement`), consider states
(:mod:`.consider`), the update algebra on the whole state (:mod:`.update`) and the filter
that prepares each frame's TIE / Schmidt update (:mod:`.tagekf`: the predict and the TIE / EKF
updates, over :mod:`.joint` for the Schmidt / augmented slots and :mod:`.base` for the state). Initialisation by PnP is
:mod:`estimator.init`, the outputs in the autopilot's frames :mod:`estimator.outputs`."""
from estimator.filter.config import CONSIDER, JOINT_MODES, MODES, PROPAGATIONS, FilterConfig, UpdateResult
from estimator.filter.consider import corner_displacement_moments, corner_displacement_nodes
from estimator.filter.measurement import (measurement_model, mount_jacobian, project_and_jacobian, project_flat,
                                          tag_noise_block)
from estimator.filter.propagation import ImuPropagation, TwistBiasPropagation, TwistPropagation, make_propagation
from estimator.filter.state import StateLayout
from estimator.filter.tagekf import FAST_MIN_BATCH, TagEKF

__all__ = ["CONSIDER", "JOINT_MODES", "MODES", "PROPAGATIONS", "FilterConfig", "UpdateResult", "TagEKF",
           "FAST_MIN_BATCH", "StateLayout", "TwistPropagation", "TwistBiasPropagation", "ImuPropagation",
           "make_propagation",
           "measurement_model", "mount_jacobian", "project_and_jacobian", "project_flat", "tag_noise_block",
           "corner_displacement_moments", "corner_displacement_nodes"]
