"""A bank of landmark filters (EKF-SLAM or SEIF) over the control noise's scale, chosen by the observations' evidence.

Multiple-model adaptive estimation (Magill 1965; Maybeck, Stochastic Models vol. 2, ch. 10): where
the ids are hidden, a control noise stated too small turns each revisit after drift into a second
landmark, and those sightings never reach the innovations an online estimate is fed
(``backends.noise_adaptation``), so no window of innovations can say the scale is wrong. Each filter
of the bank runs the same frames with one control scale (and, by default, with and without the
odometry-bias state), applying its own observation scales; each keeps the log-likelihood ratio of
its sightings against all of them being new landmarks (``log_evidence`` of each backend), the model's
evidence by the prediction-error decomposition. A filter that falls ``prune_margin`` nats behind the
best stops, and the run writes the best one's path and map. Written here because no library runs a
bank of SLAM filters with their own maps.
"""

from __future__ import annotations

from dataclasses import dataclass

from backends.config import EkfConfig, SeifConfig, with_sensor_defaults
from backends.ekf_backend import EkfSlamBackend
from backends.seif import SeifBackend
from pipeline.types import Estimate, EstimatorInput

Filter = EkfSlamBackend | SeifBackend


@dataclass
class _Member:
    """One filter of the bank and what it stands for; a stopped one keeps only its figures."""

    control_scale: float
    odometry_bias: bool
    backend: Filter | None
    stopped_at: int | None = None  # the frame where it stopped
    stopped_figures: dict | None = None

    def summary(self) -> dict:
        if self.stopped_figures is not None:
            return self.stopped_figures
        assert self.backend is not None
        return {"control_scale": self.control_scale, "odometry_bias": self.odometry_bias,
                "log_evidence": round(self.backend.log_evidence, 2), "landmarks": self.backend.filter.n_landmarks,
                "stopped_at_frame": self.stopped_at}

    def stop(self, frame: int) -> None:
        """Stop at ``frame``: its figures stay for the metrics, its filter goes (it is never written)."""
        self.stopped_at = frame
        self.stopped_figures = self.summary()
        self.backend = None


class NoiseBankBackend:
    """EKF-SLAM or the SEIF with hidden ids, its control scale (and the EKF's odometry-bias state) chosen by the evidence."""

    def __init__(self, config: EkfConfig | SeifConfig, known_correspondence: bool) -> None:
        config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)  # as each filter would
        adaptive, base = config.adaptive, config.control_covariance_scale
        assert base is not None  # filled in just above
        bias = config.odometry_bias if isinstance(config, EkfConfig) else False
        biases = (False, True) if isinstance(config, EkfConfig) and adaptive.try_odometry_bias and not bias else (bias,)
        self.members = []
        for with_bias in biases:
            for scale in adaptive.control_scales:
                update: dict = {"adaptive": adaptive.model_copy(update={"mode": "observation"}),
                                "control_covariance_scale": base * scale}
                member: Filter
                if isinstance(config, EkfConfig):
                    member = EkfSlamBackend(config.model_copy(update={**update, "odometry_bias": with_bias}),
                                            known_correspondence)
                else:
                    member = SeifBackend(config.model_copy(update=update), known_correspondence)
                self.members.append(_Member(scale, with_bias, member))
        self.margin = adaptive.prune_margin
        self.max_landmarks = adaptive.bank_max_landmarks

    @property
    def running(self) -> list[tuple[_Member, Filter]]:
        return [(m, m.backend) for m in self.members if m.backend is not None]

    def step(self, frame: EstimatorInput) -> None:
        """Every running filter takes the frame; those too far behind the best stop, and all but the
        best once one maps ``bank_max_landmarks`` (each is a full EKF: the bank holds them all)."""
        running = self.running
        for _, backend in running:
            backend.step(frame)
        best, leader = max(running, key=lambda mb: mb[1].log_evidence)
        crowded = max(backend.filter.n_landmarks for _, backend in running) >= self.max_landmarks
        for member, backend in running:
            if member is not best and (crowded or backend.log_evidence < leader.log_evidence - self.margin):
                member.stop(frame.index)

    def result(self) -> Estimate:
        """The best filter's estimate, with every filter's evidence in the metrics."""
        best, backend = max(self.running, key=lambda mb: mb[1].log_evidence)
        estimate = backend.result()
        estimate.metrics["noise_bank"] = {"chosen": {"control_scale": best.control_scale,
                                                     "odometry_bias": best.odometry_bias},
                                          "filters": [m.summary() for m in self.members]}
        return estimate
