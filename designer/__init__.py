"""dbsynth.designer — models, δ-ISS certificates, sound bounds, small gain, η conditions, tuning.

Stages (one entry point each): :func:`certify` (SDP certificates, χ/ψ bounds, small gain),
:func:`eta_bound` (Cor. 1), and the model/spec types they take.  Never imports ``abstraction``.

The public names are loaded lazily: each comes from its submodule on first access.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._lazy import keep_function_over_submodule, lazy_attributes

if TYPE_CHECKING:  # static analysers see the eager imports
    from .bounds import (
        Bound,
        BoundOptions,
        DomainError,
        UnsupportedOperation,
        enclose,
        interval_eval,
        sample_range,
        sup_abs,
    )
    from .certify import (
        Certification,
        CertifyOptions,
        SubsystemCertificate,
        certify,
        certify_distinct,
        jacobian_enclosure,
    )
    from .conditions import EtaBound, eta_bound, intersample_factor, neighbour_norm
    from .errors import UserError
    from .examples import cascade
    from .lyapunov import (
        Certificate,
        CertificateNotFound,
        JacobianEnclosure,
        LyapunovOptions,
        certificate_from_P,
        certify_quadratic,
        certify_scalar,
    )
    from .model import Box, ControlSystem, ModelError, Network
    from .smallgain import SmallGain, small_gain
    from .spec import (
        DBA,
        DPA,
        LTL,
        BoxSet,
        Complement,
        Ellipsoid,
        Intersection,
        Polytope,
        Reach,
        ReachAvoid,
        ReachStay,
        Recurrence,
        Safety,
        Set,
        Spec,
        SpecError,
        Union,
        spec_notation,
    )
    from .tuning import ConventionError, Design, DesignInfeasible, TauEdgeWarning, TuningOptions, time_scale, tune

# `certify` is both a function and the submodule defining it.  Importing it eagerly cost every user of
# the package (the abstraction path too) scipy.sparse and the certificate stack (≈ 0.2 s); instead the
# package's module class keeps the function when the import system binds the submodule (see _lazy).

_WHERE = {
    'Bound': '.bounds',
    'DomainError': '.bounds',
    'UnsupportedOperation': '.bounds',
    'BoundOptions': '.bounds',
    'enclose': '.bounds',
    'interval_eval': '.bounds',
    'sample_range': '.bounds',
    'sup_abs': '.bounds',
    'Certification': '.certify',
    'CertifyOptions': '.certify',
    'SubsystemCertificate': '.certify',
    'jacobian_enclosure': '.certify',
    'certify_distinct': '.certify',
    'certify': '.certify',
    'EtaBound': '.conditions',
    'eta_bound': '.conditions',
    'intersample_factor': '.conditions',
    'neighbour_norm': '.conditions',
    'UserError': '.errors',
    'cascade': '.examples',
    'Certificate': '.lyapunov',
    'CertificateNotFound': '.lyapunov',
    'JacobianEnclosure': '.lyapunov',
    'LyapunovOptions': '.lyapunov',
    'certificate_from_P': '.lyapunov',
    'certify_quadratic': '.lyapunov',
    'certify_scalar': '.lyapunov',
    'Box': '.model',
    'ControlSystem': '.model',
    'ModelError': '.model',
    'Network': '.model',
    'SmallGain': '.smallgain',
    'small_gain': '.smallgain',
    'BoxSet': '.spec',
    'Complement': '.spec',
    'Ellipsoid': '.spec',
    'Intersection': '.spec',
    'Polytope': '.spec',
    'ReachAvoid': '.spec',
    'Set': '.spec',
    'Spec': '.spec',
    'SpecError': '.spec',
    'Union': '.spec',
    'Safety': '.spec',
    'Reach': '.spec',
    'ReachStay': '.spec',
    'Recurrence': '.spec',
    'LTL': '.spec',
    'DBA': '.spec',
    'DPA': '.spec',
    'spec_notation': '.spec',
    'ConventionError': '.tuning',
    'Design': '.tuning',
    'DesignInfeasible': '.tuning',
    'TuningOptions': '.tuning',
    'TauEdgeWarning': '.tuning',
    'time_scale': '.tuning',
    'tune': '.tuning',
}

__all__ = [
    "Bound", "BoundOptions", "DomainError", "UnsupportedOperation", "enclose", "interval_eval", "sample_range",
    "sup_abs",
    "Certification", "CertifyOptions", "SubsystemCertificate", "certify", "certify_distinct", "jacobian_enclosure",
    "EtaBound", "eta_bound", "intersample_factor", "neighbour_norm", "cascade",
    "Certificate", "CertificateNotFound", "JacobianEnclosure", "LyapunovOptions", "certificate_from_P",
    "certify_quadratic", "certify_scalar", "Box", "ControlSystem", "ModelError", "Network", "SmallGain", "small_gain",
    "BoxSet", "Complement", "Ellipsoid", "Intersection", "Polytope", "ReachAvoid", "Set", "Spec", "SpecError", "Union",
    "Safety", "Reach", "ReachStay", "Recurrence", "LTL", "DBA", "DPA", "spec_notation",
    "UserError",
    "ConventionError", "Design", "DesignInfeasible", "TuningOptions", "TauEdgeWarning", "time_scale", "tune",
]


__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
keep_function_over_submodule(__name__, "certify")
