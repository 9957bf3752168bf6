"""Fuzzing the command line: mutated logs, pose graphs and configs through ``slamkit info``, ``run``
and ``optimize``, each case in a forked child under a 60 s alarm; every exit must be one the README
documents (0, 2, 3, 4) and none an internal error (70) or a hang.

The corpus: ``data/sample.mcap`` as recorded (many chunks) and rewritten into one chunk, and when
``../shared/data`` is beside the repository the start of the raw Intel CARMEN log, the start of the
Victoria Park landmark log, the EKF's pose graph of it (with landmarks) and the Intel pose graph,
and a config from ``slamkit config``. The
mutations: bytes flipped, the file truncated, a span zeroed, a span duplicated in place, two spans
swapped (for text files also whole lines), numbers turned into nan, inf or 1e308. Each case runs in a
forked child that is killed when it outlives the alarm (native code does not return to Python to
hear it).
Run: ``.venv/bin/python benchmarks/fuzz.py [--cases 10000] [--seed 0]``; a failing case is kept in
the work folder with the command that failed.
"""

from __future__ import annotations

import argparse
import bz2
import contextlib
import io
import multiprocessing
import multiprocessing.queues
import queue
import random
import re
import shutil
import signal
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
DOCUMENTED = {0, 2, 3, 4}  # complete; bad config or arguments; bad log; bad data
HANG_S = 60
LIGHT_RUN = ["--set", "output.formats=[tum]", "--set", "mapping.enabled=false"]  # the inputs are fuzzed, not the plots


class Hang(BaseException):
    """Raised by the alarm: not an Exception, so the CLI's last line of defence does not catch it."""


def _alarm(signum: int, frame: object) -> None:
    raise Hang()


def one_chunk_copy(source: Path, target: Path) -> Path:
    """``source`` rewritten with every message in a single chunk."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as f_in, open(target, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out, chunk_size=1 << 30)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0), dict(channel.metadata))
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        writer.finish()
    return target


def corpus(work: Path) -> dict[str, tuple[Path, Callable[[Path, Path], list[str]]]]:
    """Name -> (seed file, the command line for a mutated copy and an output folder)."""
    sample = ROOT / "data" / "sample.mcap"
    seeds: dict[str, tuple[Path, Callable[[Path, Path], list[str]]]] = {}
    # Without the CRC check a flipped byte reaches the decoders instead of failing the chunk's checksum.
    seeds["mcap-chunks"] = (sample, lambda f, out: ["run", str(f), "--topic", "/lidar/points", "--out", str(out),
                                                    "--backend", "ekf", "--set", "source.validate_crcs=false",
                                                    *LIGHT_RUN])
    seeds["mcap-one-chunk"] = (one_chunk_copy(sample, work / "one-chunk.mcap"),
                               lambda f, out: ["run", str(f), "--topic", "/scan", "--out", str(out), "--backend", "graph",
                                               *LIGHT_RUN])
    seeds["mcap-info"] = (sample, lambda f, out: ["info", str(f), "--frames", "--topic", "/lidar/points"])
    intel, victoria, graph = (SHARED / "laser-2d" / "intel.clf.bz2", SHARED / "victoria-park" / "victoria_park.txt",
                              SHARED / "posegraphs" / "intel.g2o")
    if intel.exists():
        lines = [line for line in bz2.open(intel, "rt") if line.startswith(("FLASER", "ODOM"))][:120]
        (work / "intel-start.clf").write_text("".join(lines))
        seeds["carmen"] = (work / "intel-start.clf",
                           lambda f, out: ["run", str(f), "--out", str(out), "--backend", "graph", *LIGHT_RUN])
    if victoria.exists():
        (work / "victoria-start.txt").write_text("".join(open(victoria).readlines()[:400]))
        seeds["landmarks"] = (work / "victoria-start.txt",
                              lambda f, out: ["run", str(f), "--out", str(out), "--backend", "ekf", *LIGHT_RUN])
        from pipeline.config import load_config
        from pipeline.runner import run

        # A run's own pose graph, with landmarks (EDGE_SE2_XY, which slamkit reads itself).
        landmark_graph = run(work / "victoria-start.txt", load_config(backend="ekf"), work / "seed-run").folder
        seeds["g2o-landmarks"] = (landmark_graph / "pose_graph.g2o",
                                  lambda f, out: ["optimize", str(f), "--out", str(out / "solved.g2o"), "--kernel", "huber"])
    if graph.exists():
        seeds["g2o"] = (graph, lambda f, out: ["optimize", str(f), "--out", str(out / "solved.g2o")])
    from pipeline.config import SlamkitConfig, config_as_yaml

    (work / "config.yaml").write_text(config_as_yaml(SlamkitConfig(), with_descriptions=False))
    seeds["config"] = (work / "config.yaml", lambda f, out: ["config", "-c", str(f)])
    return seeds


_NUMBER = re.compile(rb"-?\d+\.?\d*(e-?\d+)?")


def mutate(data: bytes, text: bool, rng: random.Random) -> tuple[bytes, str]:
    """One mutation of ``data`` and its name."""
    kinds = ["flip", "truncate", "zero", "duplicate", "swap"] + (["lines", "number"] if text else [])
    kind = rng.choice(kinds)
    n = len(data)
    a, b = sorted(rng.randrange(n) for _ in range(2))
    if kind == "flip":
        out = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            out[rng.randrange(n)] ^= 1 << rng.randrange(8)
        return bytes(out), kind
    if kind == "truncate":
        return data[:a], kind
    if kind == "zero":
        span = min(b - a, rng.choice([1, 4, 64, 4096]))
        return data[:a] + bytes(span) + data[a + span:], kind
    if kind == "duplicate":
        span = min(b - a, rng.choice([16, 256, 8192]))
        return data[:a + span] + data[a:a + span] + data[a + span:], kind
    if kind == "swap":
        span = min((b - a) // 2, rng.choice([16, 256, 8192]))
        return data[:a] + data[b - span:b] + data[a + span:b - span] + data[a:a + span] + data[b:], kind
    lines = data.splitlines(keepends=True)
    if kind == "lines" and len(lines) > 2:
        i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
        action = rng.choice(["delete", "duplicate", "swap"])
        if action == "delete":
            del lines[i]
        elif action == "duplicate":
            lines.insert(j, lines[i])
        else:
            lines[i], lines[j] = lines[j], lines[i]
        return b"".join(lines), f"lines-{action}"
    matches = list(_NUMBER.finditer(data))
    if not matches:
        return data[:a], "truncate"
    m = rng.choice(matches)
    return data[:m.start()] + rng.choice([b"nan", b"inf", b"-inf", b"1e308", b"0", b"-1"]) + data[m.end():], "number"


def _child(arguments: list[str], results: "multiprocessing.queues.Queue") -> None:
    results.put(run_case(arguments))


def isolated_case(arguments: list[str]) -> tuple[int | str, str]:
    """``run_case`` in a forked child (cheap: every module is loaded already), killed after ``HANG_S``:
    a loop inside GTSAM or numpy never returns to Python, so the alarm alone cannot stop it."""
    context = multiprocessing.get_context("fork")
    results = context.Queue()
    child = context.Process(target=_child, args=(arguments, results))
    child.start()
    child.join(HANG_S + 5)
    if child.is_alive():
        child.kill()
        child.join()
        return "hang", f"killed after {HANG_S + 5} s"
    try:
        return results.get(timeout=5)
    except queue.Empty:
        return f"died ({child.exitcode})", "the child ended without a result (a crash in native code)"


def run_case(arguments: list[str]) -> tuple[int | str, str]:
    """The CLI in this process: its exit code (or "hang") and the last line it printed to stderr."""
    import cli

    stderr = io.StringIO()
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    saved, sys.argv = sys.argv, ["slamkit", *arguments]
    code: int | str
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            cli.main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except Hang:
        code = "hang"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the CLI turns SIGTERM into Ctrl-C; the fuzzer stops on it
        sys.argv = saved  # the script's own arguments name its results file
    lines = [line for line in stderr.getvalue().splitlines() if line.strip()]
    return code, lines[-1] if lines else ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None, help="Folder for the mutated files (default: a temporary one)")
    parser.add_argument("--no-record", action="store_true", help="Do not write docs/results/fuzz.md (a test's subset)")
    args = parser.parse_args()
    return 1 if fuzz(args.cases, args.seed, args.work) else 0


def fuzz(cases: int, seed: int, work: Path | None = None) -> list[tuple[str, list[str], int | str, str]]:
    """``cases`` mutated inputs through the CLI; prints the exit codes per corpus and every case that
    ended undocumented (kept in ``work``), and returns those."""
    import logging

    logging.disable(logging.CRITICAL)  # the cases' warnings are expected; the exit codes are the verdict
    work = work or Path(tempfile.mkdtemp(prefix="slamkit-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    seeds = corpus(work)
    originals = {name: path.read_bytes() for name, (path, _) in seeds.items()}
    codes: dict[str, Counter] = {name: Counter() for name in seeds}
    failures = []
    started = time.perf_counter()
    for case in range(cases):
        name = list(seeds)[case % len(seeds)]
        path, command = seeds[name]
        data, kind = mutate(originals[name], name in ("carmen", "landmarks", "g2o", "config"), rng)
        suffix = "".join(path.suffixes[-1:]) if name != "carmen" else ".clf"
        mutated = work / f"case{suffix}"
        mutated.write_bytes(data)
        out = work / "out"
        arguments = command(mutated, out)
        code, last = isolated_case(arguments)
        shutil.rmtree(out, ignore_errors=True)
        codes[name][code] += 1
        if code not in DOCUMENTED:
            kept = work / f"failure-{case}{suffix}"
            kept.write_bytes(data)
            failures.append((name, [a if a != str(mutated) else str(kept) for a in arguments], code, last))
            print(f"case {case} ({name}, {kind}): exit {code}: {last}\n  slamkit {' '.join(failures[-1][1])}", flush=True)
        if (case + 1) % 1000 == 0:
            print(f"{case + 1} cases, {len(failures)} undocumented, {time.perf_counter() - started:.0f} s", flush=True)
    seconds = time.perf_counter() - started
    for name, counter in codes.items():
        print(f"{name:15} {sum(counter.values()):6d} cases, exits: "
              + ", ".join(f"{code}: {count}" for code, count in sorted(counter.items(), key=lambda kv: str(kv[0]))))
    print(f"{cases} cases in {seconds:.0f} s: {len(failures)} undocumented exits (internal errors or hangs)")
    return failures


if __name__ == "__main__":
    from benchmarks.results import recorded

    if "--no-record" in sys.argv:
        sys.exit(main())
    with recorded("fuzz"):
        status = main()
    sys.exit(status)
