# slamkit: `make demo` sets up and runs the main job on the sample log; `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup system-deps demo test lint bench clean

# The package byte-compiled at each setup: an editable install is not, and where PYTHONDONTWRITEBYTECODE
# is set (as on this project's machines) every start compiled its modules again (0.1 s of a run's start).
setup: system-deps $(STAMP)
	@$(PY) -m compileall -q -j 0 cli.py pipeline backends features

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,lint]"
	touch $(STAMP)

# open3d loads libusb-1.0 at import; install it when we may, name it when we may not.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing the Debian package libusb-1.0-0 (open3d needs it)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	else \
		echo "open3d needs the system library libusb-1.0: install the Debian package libusb-1.0-0 (sudo apt-get install libusb-1.0-0)"; \
		exit 1; \
	fi

# The whole chain: read the embedded sample, simulate a park drive with exact truth, run odometry +
# trunk extraction + EKF-SLAM on it (run folder in runs/latest), and evaluate the result with evo.
demo: setup
	$(VENV)/bin/slamkit info data/sample.mcap
	$(VENV)/bin/slamkit simulate --world park --duration 10 --seed 0 --sensors lidar,imu,odometry --out runs/demo/park.mcap --plot runs/demo/park.png
	$(VENV)/bin/slamkit run runs/demo/park.mcap --backend ekf --out runs
	$(VENV)/bin/slamkit eval runs/latest/trajectory.tum runs/latest/ground_truth.tum

# One BLAS and one OpenMP thread, as cli.py sets for every run (benchmarks/blas_threads.py): the tests that run in-process get them too.
test: setup
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest

# ruff (pycodestyle with the line length, pyflakes, bugbear, complexity) and mypy, as CI runs them.
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

bench: setup
	$(PY) benchmarks/ingest.py
	$(PY) benchmarks/simulate.py
	$(PY) benchmarks/odometry.py
	$(PY) benchmarks/ekf.py
	$(PY) benchmarks/graph.py
	$(PY) benchmarks/laser_slam.py
	$(PY) benchmarks/visual_odometry.py
	$(PY) benchmarks/startup.py
	$(PY) benchmarks/fuzz.py --cases 10000

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
