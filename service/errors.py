"""Domain exceptions; service/api/errors.py maps each to an HTTP status code, in one place."""


class CorsairError(Exception):
    """Base class: every error the service reports to a caller on purpose."""

    code = "corsair_error"


class InvalidPointCloud(CorsairError):
    """The points are not a usable (N, 3) finite cloud: wrong shape, NaN/inf, too few points."""

    code = "invalid_point_cloud"


class PointCloudReadError(InvalidPointCloud):
    """A file could not be read as a point cloud or mesh."""

    code = "unreadable_file"


class TooManyPoints(CorsairError):
    """The cloud is larger than the configured limit."""

    code = "too_many_points"


class UnknownCategory(CorsairError):
    code = "unknown_category"


class UnknownModel(CorsairError):
    code = "unknown_model"


class InvalidRequest(CorsairError):
    """A request parameter is out of its allowed range (k, G, ...)."""

    code = "invalid_request"


class IndexMismatch(CorsairError):
    """The index was built with a different feature extractor than the one the service runs."""

    code = "index_mismatch"


class NotReady(CorsairError):
    code = "not_ready"


class Unauthorized(CorsairError):
    """The operation needs an API key and the request sent none."""

    code = "unauthorized"


class Forbidden(CorsairError):
    """The request's API key is not the configured one."""

    code = "forbidden"


class Conflict(CorsairError):
    """The request is ambiguous or clashes with the index's state (e.g. a cad_id in two
    categories and no category given)."""

    code = "conflict"


class PreconditionFailed(CorsairError):
    """A write's If-Match does not name the model's current version (or the model is absent)."""

    code = "precondition_failed"


class IdempotencyKeyReused(CorsairError):
    """An Idempotency-Key first used for a request with other content."""

    code = "idempotency_key_reused"


class ViewerNotBuilt(CorsairError):
    """The web viewer's assets were not built into this installation."""

    code = "viewer_not_built"
