"""Bodies of the endpoints that hand clouds back: a file decoded as the service reads it, a
catalog model's stored points, a demo scan (the viewer's data, usable by any client)."""

from pydantic import BaseModel, Field

from service.api.points import POINTS_DESCRIPTION, EncodedPoints, Points


class DecodeRequest(BaseModel):
    points: Points = Field(description=POINTS_DESCRIPTION)


class DecodedPoints(BaseModel):
    n_points: int = Field(description="points in the cloud, all of them returned")
    source: str = Field(description="the uploaded file's name, or json")
    points: EncodedPoints = Field(
        description="the cloud exactly as /register and /retrieve read it (a mesh sampled, as "
        "they sample it), float32 base64: send it back as `points` to register that cloud"
    )


class ModelPoints(BaseModel):
    cad_id: str = Field(description="the model's id")
    category: str = Field(description="its category")
    n_points: int = Field(description="points stored for the model")
    points: EncodedPoints = Field(
        description="at most max_points of the stored points (every k-th), float32 base64, in "
        "the model's own frame and query units: pose them by a registration's R, p"
    )


class DemoScan(BaseModel):
    category: str = Field(description="the scanned model's category")
    cad_id: str = Field(description="the scanned model")
    partial: bool = Field(description="only the side visible from a random viewpoint")
    seed: int = Field(description="the seed every random draw came from")
    points: EncodedPoints = Field(description="the scan, float32 base64, query units")
    s: float = Field(description="the true scale (1 unless asked): scan ≈ s * R @ cad + p")
    R: list[list[float]] = Field(description="the true rotation")
    p: list[float] = Field(description="the true translation")
    T: list[list[float]] = Field(description="4 x 4 [[s R, p], [0, 1]]")
