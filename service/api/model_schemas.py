"""Request and response bodies of the CAD library endpoints (/models)."""

from typing import Literal

from pydantic import BaseModel, Field

from service.api.points import Points
from service.library import NAME_PATTERN

NAME_RULE = "1-128 letters, digits, '.', '_' or '-', starting with a letter or digit"


class ModelUpload(BaseModel):
    cad_id: str = Field(
        description=f"the model's id within its category: {NAME_RULE}",
        json_schema_extra={"pattern": NAME_PATTERN},
        examples=["my-chair-01"],
    )
    category: str = Field(
        description=f"created if new: {NAME_RULE}",
        json_schema_extra={"pattern": NAME_PATTERN},
        examples=["chair"],
    )
    points: Points = Field(
        description="the CAD model's points, N x 3, in its own canonical frame and in the units "
        "of the queries: nested lists or the base64 form (or, as a multipart upload, a mesh or "
        "point-cloud file in the part 'file'); stored voxel-downsampled"
    )
    symmetry_classes: int | None = Field(
        None,
        ge=1,
        le=8,
        description="this model's G (1 = no symmetry); null: its category's. A new category "
        "takes this G too, else the configured one for its name",
    )
    source: str = Field(
        "http-upload", max_length=256, description="where the model came from, free text"
    )


class ModelInfo(BaseModel):
    cad_id: str = Field(description="the model's id, unique within its category")
    category: str = Field(description="its category")
    source: str = Field(description="where it came from: a file path, http-upload, generated:...")
    n_points: int = Field(description="points stored, after voxel downsampling")
    symmetry_classes: int | None = Field(description="the model's own G; null: its category's")
    version: int = Field(
        description="grows with every write of the model and is never reused; its ETag is "
        '"<category>/<cad_id>/<version>", the value If-Match takes'
    )


class ModelList(BaseModel):
    total: int = Field(description="models matching the filter, over all pages")
    offset: int = Field(description="models skipped before this page")
    limit: int = Field(description="page size asked for")
    models: list[ModelInfo] = Field(description="ordered by category, then cad_id")


class ModelWritten(ModelInfo):
    result: Literal["created", "replaced"] = Field(
        description="created (201): a new cad_id; replaced (200): the model of that cad_id was "
        "replaced"
    )
    category_created: bool = Field(description="the category did not exist before this upload")
