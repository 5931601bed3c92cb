"""dbsynth.designer — models, δ-ISS certificates, sound bounds, small gain, η conditions, tuning.

Stages (one entry point each): :func:`certify` (SDP certificates, χ/ψ bounds, small gain),
:func:`eta_bound` (Cor. 1), and the model/spec types they take.  Never imports ``abstraction``.
"""

from .bounds import Bound, BoundOptions, enclose, interval_eval, sample_range, sup_abs
from .certify import Certification, CertifyOptions, SubsystemCertificate, certify, jacobian_enclosure
from .conditions import EtaBound, eta_bound, intersample_factor, neighbour_norm
from .examples import cascade
from .lyapunov import (
                       Certificate,
                       CertificateNotFound,
                       JacobianEnclosure,
                       LyapunovOptions,
                       certificate_from_P,
                       certify_quadratic,
)
from .model import Box, ControlSystem, ModelError, Network
from .smallgain import SmallGain, small_gain
from .spec import BoxSet, Complement, Ellipsoid, Intersection, Polytope, ReachAvoid, Set, Union
from .tuning import Design, DesignInfeasible, TuningOptions, tune

__all__ = [
    "Bound", "BoundOptions", "enclose", "interval_eval", "sample_range", "sup_abs",
    "Certification", "CertifyOptions", "SubsystemCertificate", "certify", "jacobian_enclosure",
    "EtaBound", "eta_bound", "intersample_factor", "neighbour_norm", "cascade",
    "Certificate", "CertificateNotFound", "JacobianEnclosure", "LyapunovOptions", "certificate_from_P",
    "certify_quadratic", "Box", "ControlSystem", "ModelError", "Network", "SmallGain", "small_gain",
    "BoxSet", "Complement", "Ellipsoid", "Intersection", "Polytope", "ReachAvoid", "Set", "Union",
    "Design", "DesignInfeasible", "TuningOptions", "tune",
]
