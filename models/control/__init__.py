"""Control (Problem 1.1): the requests and responses of ``/v1/control/density-feedback``,
``/v1/control/covariance-steering`` and ``/v1/control/density-steering``, one module each.
"""

from models.control.covariance import (
    ChanceConstraintSpec,
    ChanceMargins,
    CovarianceSteeringRequest,
    CovarianceSteeringResponse,
    SteeringMethod,
    StochasticSystem,
    TerminalCondition,
)
from models.control.density_steering import (
    DensitySteeringMethod,
    DensitySteeringRequest,
    DensitySteeringResponse,
    Dynamics,
    EvaluateAt,
    Evaluated,
)
from models.control.feedback import DensityFeedbackRequest, DensityFeedbackResponse, FeedbackHorizonResult, Objective
from models.control.policies import AffinePolicyResult, GridPolicyResult, SamplesPolicyResult

__all__ = [
    "AffinePolicyResult",
    "ChanceConstraintSpec",
    "ChanceMargins",
    "CovarianceSteeringRequest",
    "CovarianceSteeringResponse",
    "DensityFeedbackRequest",
    "DensityFeedbackResponse",
    "DensitySteeringMethod",
    "DensitySteeringRequest",
    "DensitySteeringResponse",
    "Dynamics",
    "EvaluateAt",
    "Evaluated",
    "FeedbackHorizonResult",
    "GridPolicyResult",
    "Objective",
    "SamplesPolicyResult",
    "SteeringMethod",
    "StochasticSystem",
    "TerminalCondition",
]
