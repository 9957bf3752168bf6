"""Memory of ``slamkit run --backend none`` with every output over a long drive: peak RSS, and RSS
early and late in the frames, from /proc of the running command (issue 26: a 10-minute drive, 32
beams, 6,000 sweeps: peak at most 1.5 GB, RSS at minute 10 within 10% of minute 2).

Simulates the drive (``--minutes`` of the city at 10 Hz) unless ``--log`` names one, runs the command as a
user does (``python -m cli run``, from ``--root``: a checkout of another commit measures that
commit), samples VmRSS every ``--every`` seconds, and prints the peak, the RSS at 20% and at 100% of
the frames (the run's wall time less its outputs: minutes 2 and 10 of a 10-minute drive, the frame
rate being steady), their ratio, and the run folder's size.
Run: ``.venv/bin/python benchmarks/memory.py [--minutes 10] [--beams 32] [--log drive.mcap] [--root DIR]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.results import recorded  # noqa: E402


def rss_mb(pid: int) -> float | None:
    """The process's resident set in MB, None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def folder_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def simulated(folder: Path, minutes: float, beams: int) -> Path:
    log = folder / "drive.mcap"
    subprocess.run([sys.executable, "-m", "cli", "simulate", "--world", "city", "--duration", str(minutes * 60),
                    "--lidar-beams", str(beams), "--seed", "0", "--out", str(log)], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    return log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--beams", type=int, default=32)
    parser.add_argument("--log", type=Path, help="a log to run instead of simulating one")
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout whose slamkit runs")
    parser.add_argument("--every", type=float, default=0.5, help="seconds between samples")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or simulated(Path(tmp), args.minutes, args.beams)
        command = [sys.executable, "-m", "cli", "run", str(log.resolve()), "--backend", "none", "--out", f"{tmp}/runs"]
        started = time.perf_counter()
        process = subprocess.Popen(command, cwd=args.root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        samples: list[tuple[float, float]] = []
        while process.poll() is None:
            value = rss_mb(process.pid)
            if value is not None:
                samples.append((time.perf_counter() - started, value))
            time.sleep(args.every)
        wall = time.perf_counter() - started
        if process.returncode != 0:
            raise SystemExit(f"{' '.join(command)} exited {process.returncode}: {process.stderr.read()[-2000:]}")
        folder = Path(tmp) / "runs" / "latest"
        metrics = json.loads((folder / "metrics.json").read_text())
        run_folder_mb = folder_mb(folder.resolve())
        log_gb = log.stat().st_size / 1e9
    frames_end = wall - float(metrics["output_seconds"])

    def at(share: float) -> float:
        moment = share * frames_end
        return min(samples, key=lambda s: abs(s[0] - moment))[1]

    early, late = at(0.2), at(1.0)
    print(f"{' '.join(command[2:])}  (from {args.root})")
    print(f"{metrics['frames']} frames in {wall:.0f} s ({metrics['frames_per_second']:.1f} frames/s), outputs "
          f"{metrics['output_seconds']:.0f} s; log {log_gb:.2f} GB")
    print(f"peak RSS {max(v for _, v in samples):.0f} MB; RSS at 20% of the frames {early:.0f} MB, at their end "
          f"{late:.0f} MB (ratio {late / early:.2f}); run folder {run_folder_mb:.0f} MB")
    print("RSS by tenths of the frames (MB): " + " ".join(f"{at(k / 10):.0f}" for k in range(1, 11)))


if __name__ == "__main__":
    with recorded("memory"):
        main()
