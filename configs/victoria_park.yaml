# Victoria Park (GTSAM's victoria_park.txt) with the landmark ids hidden from the filter:
#   slamkit run ../shared/data/victoria-park/victoria_park.txt --config configs/victoria_park.yaml
# The file's noise is fixed for every line (odometry 1e-4/4e-6/4e-6, landmarks 0.4 m^2). Against GTSAM's
# batch solution of the same file the landmark residuals are 0.26/0.35 m (R = 0.4 overstates them).
# The odometry's heading drifts one way: the batch solution turns 0.10 degrees per metre more than the
# odometry says, over 4 km, which no zero-mean control noise describes; the filter estimates that bias
# (and a scale on the turns) in its state and ends at 0.0018 rad/m, what a least-squares fit to the batch
# solution gives. Its turns are noisier than the file states, hence the control scale. A third of the
# trees are seen once or twice (28 once, 15 twice) and the log has no clutter, so probation is off:
# a landmark counts from its first sighting and is never removed.
# Control scales 5-7 with observation scales 0.15-0.35, and 10 with 0.15-0.25, give the same association
# within 0.005 (10 with 0.35, and 14 with 0.25, fall apart: a second map again).
# Found with the LANDMARK covariance read as the x-y covariance it says (source.landmark_noise=cartesian);
# under load2D's reading (bearing sigma 0.2 rad) these scales give 232 landmarks, precision 0.936.
# Without this file the default noise bank (backend.adaptive.mode=auto) finds its own: 137 landmarks, precision
# 0.962, recall 0.960 (docs/backends.md). This file's scales are its own model, so the bank is off here.
source:
  landmark_noise: cartesian
backend:
  kind: ekf
  association: unknown
  observation_covariance_scale: 0.25
  control_covariance_scale: 7
  odometry_bias: true
  min_sightings: 1
  adaptive:
    mode: report
