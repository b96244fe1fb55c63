"""The ``[plant]`` section of a rig file: the simulated plant's blocks and effects (pydantic)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class PlantConfig(BaseModel):
    """The simulated plant. Blocks and effects are filled in by ``sim_backends``."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    seed: int = Field(0, ge=0, description="seed of every noise source in the plant")
