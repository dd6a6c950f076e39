"""Python client of the corsair service: CAD retrieval and registration of partial point clouds.

from corsair_client import CorsairClient

with CorsairClient(base_url="http://127.0.0.1:8000") as corsair:
    pose = corsair.register(xyz, "chair")      # xyz: (N, 3) array, lists, Open3D cloud, path
    print(pose.cad_id, pose.status, pose.R, pose.p)   # query ≈ R @ cad_point + p
"""

from corsair_client._async_client import AsyncCorsairClient
from corsair_client._base import DEFAULT_BASE_URL, DEFAULT_TIMEOUT, VERSION
from corsair_client._client import CorsairClient
from corsair_client._errors import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    BadRequestError,
    ConflictError,
    CorsairError,
    ForbiddenError,
    NotFoundError,
    OverloadedError,
    PayloadTooLargeError,
    PreconditionFailedError,
    RequestTooLargeError,
    ResponseValidationError,
    ServerError,
    UnauthorizedError,
)
from corsair_client._models import (
    Alternative,
    CategoryChoice,
    DecodedPoints,
    DemoScan,
    ErrorBody,
    ErrorDetail,
    ExtractorVersion,
    Health,
    IndexCategory,
    Limits,
    ModelInfo,
    ModelList,
    ModelPoints,
    ModelWritten,
    OtherPose,
    Ready,
    RegisterBatchResponse,
    RegisterResponse,
    RegistrationStatus,
    RetrieveHit,
    RetrieveResponse,
    Version,
)
from corsair_client._points import encode_points
from corsair_client._retry import (
    DEFAULT_DEADLINE,
    DEFAULT_MAX_RETRIES,
    INITIAL_RETRY_DELAY,
    MAX_RETRY_DELAY,
)

__version__ = VERSION

__all__ = [
    "DEFAULT_BASE_URL",
    "DEFAULT_DEADLINE",
    "DEFAULT_MAX_RETRIES",
    "DEFAULT_TIMEOUT",
    "INITIAL_RETRY_DELAY",
    "MAX_RETRY_DELAY",
    "APIConnectionError",
    "APIStatusError",
    "APITimeoutError",
    "Alternative",
    "CategoryChoice",
    "AsyncCorsairClient",
    "BadRequestError",
    "ConflictError",
    "CorsairClient",
    "CorsairError",
    "DecodedPoints",
    "DemoScan",
    "ErrorBody",
    "ErrorDetail",
    "ExtractorVersion",
    "ForbiddenError",
    "Health",
    "IndexCategory",
    "Limits",
    "ModelInfo",
    "ModelList",
    "ModelPoints",
    "ModelWritten",
    "NotFoundError",
    "OtherPose",
    "OverloadedError",
    "PayloadTooLargeError",
    "PreconditionFailedError",
    "Ready",
    "RegisterBatchResponse",
    "RegisterResponse",
    "RegistrationStatus",
    "RequestTooLargeError",
    "ResponseValidationError",
    "RetrieveHit",
    "RetrieveResponse",
    "ServerError",
    "UnauthorizedError",
    "Version",
    "encode_points",
]
