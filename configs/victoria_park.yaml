# Victoria Park (GTSAM's victoria_park.txt) with the landmark ids hidden from the filter:
#   slamkit run ../shared/data/victoria-park/victoria_park.txt --backend ekf --config configs/victoria_park.yaml
# The file's noise is fixed for every line (odometry 1e-4/4e-6/4e-6, landmarks 0.4 m^2). Against GTSAM's
# batch solution of the same file the landmark residuals are 0.26/0.35 m (R = 0.4 overstates them)
# while the heading errors of the odometry grow with the turn rate and reach several degrees after long
# loops (the odometry covariance understates them): hence the two scales below.
backend:
  association: unknown
  observation_covariance_scale: 0.25
  control_covariance_scale: 10
