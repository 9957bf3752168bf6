"""The estimator's config: association, landmark probation and where landmarks are expected."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class BackendConfig(BaseModel):
    """EKF-SLAM options (``--set backend.KEY=VALUE``)."""

    model_config = ConfigDict(extra="forbid")

    map: str | None = Field(None, description="A landmarks.json (from a run): localize on this fixed map instead of mapping (EKF localization)")
    control_covariance_scale: float = Field(
        1.0, gt=0, description="Multiply every control covariance by this (logs that understate their odometry noise)")
    observation_covariance_scale: float = Field(
        1.0, gt=0, description="Multiply every observation covariance R by this (logs that misstate their sensor noise)")
    odometry_alphas: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0), description="Odometry motion model noise alpha1..alpha4 added to each control's covariance "
        "(rotation noise from rotation, from translation; translation noise from translation, from rotation)")
    first_estimate_jacobians: bool = Field(True, description="Linearize at first estimates (FEJ-EKF) so the filter stays consistent")
    association: Literal["auto", "known", "unknown"] = Field(
        "auto", description="Correspondence: known (the log's landmark ids), unknown (Mahalanobis), auto (known when the log has ids)")
    known_gate_probability: float | None = Field(
        None, gt=0, lt=1, description="Known correspondence: reject an observation beyond this chi-square quantile of its id's "
        "landmark as a wrong id (off by default: after a long loop true revisits reach D^2 of 80)")
    joint_compatibility: bool = Field(False, description="Unknown correspondence by JCBB instead of one-by-one maximum likelihood")
    gate_probability: float = Field(0.999, gt=0, lt=1, description="Chi-square gate: an observation may pair with a landmark inside this quantile")
    new_landmark_probability: float = Field(
        0.999999, gt=0, lt=1, description="alpha: beyond this chi-square quantile of every landmark an observation starts a new one")
    joint_probability: float = Field(0.99, gt=0, lt=1, description="JCBB: chi-square quantile a joint hypothesis must stay inside")
    min_sightings: int = Field(2, ge=1, description="Probation: sightings before a candidate landmark counts as confirmed")
    candidate_sightings: int = Field(
        3, ge=1, description="Ambiguous observations (between the gate and alpha) wait outside the map until this many agree")
    candidate_max_age: int = Field(30, ge=1, description="Frames an ambiguous candidate waits for its next sighting before it expires")
    existence_hit: float = Field(1.0, gt=0, description="Existence log-odds added per sighting")
    existence_miss: float = Field(0.35, ge=0, description="Existence log-odds taken per scan where the landmark was expected in view but not seen")
    existence_max: float = Field(4.0, gt=0, description="Cap on the existence log-odds (so a landmark that vanishes is removed in time)")
    existence_remove: float = Field(-1.0, description="A landmark whose existence log-odds falls below this is removed")
    view_range_m: float = Field(15.0, gt=0, description="Landmarks nearer than this (and inside the field of view) are expected to be seen")
    view_fov_deg: float = Field(160.0, gt=0, le=360, description="Field of view, centred ahead, where landmarks are expected to be seen")
    use_signature: bool = Field(True, description="Use observation signatures (e.g. trunk radius) in association when they are given")
