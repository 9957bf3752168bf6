"""Which extractors a run uses and each one's options (``--set features.KEY=VALUE``)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from features.poles import PoleConfig


class FeaturesConfig(BaseModel):
    """The feature stage."""

    model_config = ConfigDict(extra="forbid")

    extractors: list[str] = Field(default_factory=lambda: ["poles"], description="Extractors to run, by name")
    poles: PoleConfig = Field(default_factory=PoleConfig, description="Poles and trunks in 3D clouds")
