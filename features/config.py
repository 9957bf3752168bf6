"""Which extractors a run uses and each one's options (``--set features.KEY=VALUE``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from features.planes import PlaneConfig
from features.poles import PoleConfig
from features.scan2d import CornerConfig, LineConfig, MinimaConfig, SliceConfig
from pipeline.vision.config import VisualConfig


class FeaturesConfig(BaseModel):
    """The feature stage."""

    model_config = ConfigDict(extra="forbid")

    extractors: list[str] = Field(default_factory=lambda: ["poles", "lines", "corners", "minima", "orb"],
                                  description="Extractors to run, by name (each reads only the sensors it can); "
                                  "'slice' (corners and minima of a horizontal slice of 3D clouds), 'planes' "
                                  "(ground and walls of 3D clouds) and 'sift' (SIFT keypoints of RGB-D images) "
                                  "are available too")
    vertical: Literal["base", "odometry"] = Field(
        "base", description="The vertical a 3D sweep's points are read along before poles are fitted: 'base', each "
        "sweep's own (a trunk's sighting moves with the base's lean, by its height times the tilt), or 'odometry', the "
        "odometry frame's (the sightings agree from sweep to sweep: on a 60 s simulated park the path's NEES is in band "
        "on 99.5% of frames, against 91.3%, but where the odometry's own attitude errs, on a city drive at 15 m/s, it "
        "falls from 84% to 53%; docs/features.md)")
    poles: PoleConfig = Field(default_factory=PoleConfig, description="Poles and trunks in 3D clouds")
    lines: LineConfig = Field(default_factory=LineConfig, description="Line segments of 2D scans")
    corners: CornerConfig = Field(default_factory=CornerConfig, description="Corners of 2D scans")
    minima: MinimaConfig = Field(default_factory=MinimaConfig, description="Local minima of range (narrow objects) in 2D scans")
    slice: SliceConfig = Field(default_factory=SliceConfig, description="A horizontal slice of 3D clouds, as a 2D scan")
    planes: PlaneConfig = Field(default_factory=PlaneConfig, description="Planes (ground, walls) of 3D clouds")
    orb: VisualConfig = Field(default_factory=VisualConfig, description="ORB keypoints of RGB-D images, with depth")
    sift: VisualConfig = Field(default_factory=lambda: VisualConfig(max_features=2000),
                               description="SIFT keypoints of RGB-D images, with depth (SURF is not in "
                               "opencv-python-headless: it is patented and left out of the build)")
