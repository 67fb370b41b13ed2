"""Benchmark robotd's SLAM: real-scan logs against the C++ gmapping, and simulated rooms.

Logs (default): every log of the anchor table of shared/datasets/README.md (intel, aces,
csail, infinite-corridor, seattle, fr079 last: 4791 scans). For each log and odometry variant
``--odom PROFILE:SEED`` (default ``default:1``; the anchor also has ``hard:7`` for intel and
aces), ``shared/tools/slam_bench.py make <log> --seed SEED --profile PROFILE`` (once, cached),
then ``python -m robotd.slam.offline`` with 30 particles, maxUrange = maxRange = 49.9,
linearUpdate = angularUpdate = 0 (as the C++ run) for each filter seed, then
``slam_bench.py eval --json``. One table: per log and variant the median over filter seeds of
the all/loop translation error and the whole process's wall time per scan, beside the C++
figures (copied from that README as data, see ``CPP``) and a verdict. A variant without C++
figures (e.g. ``default:2``) is judged against C++ on the same log's ``default:1``.

The machine is shared: the load average before and after each run is printed with it, and
timings under load are inflated. Each run is saved under ``--work``; ``--reuse`` reads saved
runs, so the table can be assembled from several short runs (each names its commit).

    .venv/bin/python bench/slam.py --odom default:1 default:2 --where-cpp hard:7  # all
    .venv/bin/python bench/slam.py --logs intel aces --odom hard:7 --seeds 1 2

Simulated rooms (``--sim``): robotd.sim's world with its lidar, Kobuki and gyro noise, read
through the drivers' byte codecs and driven round the circle (tests/slam/support_world.py), each
robot's SLAM fed exactly as the plugin feeds it (:class:`~robotd.slam.frontend.SlamFrontEnd`),
faster than real time. Per robot: the error of the pose SLAM published at every scan
against the truth (mean and max, translation and heading, as ``robotd sim``'s report),
and the filter's CPU time per update; then medians over robots and seeds per scene.
``--settings sim`` uses the benches' SLAM settings (``BENCH_SLAM`` in
tests/slam/support_world.py), ``shipped`` those of configs/lyon.yaml; ``--set KEY=VALUE``
changes one of them (a SlamConfig field, its value read as YAML).

    .venv/bin/python bench/slam.py --sim --scenes chair_and_box square4 --sim-seeds 1 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent.parent / "shared" if (ROOT.parent.parent / "shared").is_dir() else None

DATASETS = {
    "intel": "intel-corrected.log.gz",
    "aces": "aces-corrected.log.gz",
    "fr079": "freiburg-079-corrected.log.gz",
    "csail": "csail-corrected.log.gz",
    "infinite-corridor": "infinite-corridor-corrected.log.gz",
    "seattle": "seattle-corrected.log.gz",
}
# fr079 (4791 scans) last: the long one.
DEFAULT_LOGS = ["intel", "aces", "csail", "infinite-corridor", "seattle", "fr079"]


class Cpp(NamedTuple):
    """One row of the C++ gmapping figures: (mean, std) of local / loop / all trans error."""

    odom_loop: float
    trans: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    rot: tuple[float, float, float]
    ms: float
    rss: float


# Copied as data from shared/datasets/README.md, "The anchor": OpenSLAM gmapping at -O3,
# slam_gmapping defaults, 30 particles, every scan, maxrange = maxUrange = 49.9 m, median over
# its seeds 1-3 of each mean +- std; ms/scan is the whole process's wall time on one core of
# this machine. Keyed by (log, odometry variant "profile:seed" of ``slam_bench.py make``).
CPP: dict[tuple[str, str], Cpp] = {
    ("intel", "default:1"): Cpp(
        9.15, ((0.042, 0.032), (0.048, 0.037), (0.045, 0.033)), (0.70, 0.60, 0.66), 67, 71
    ),
    ("aces", "default:1"): Cpp(
        3.18, ((0.066, 0.056), (0.525, 0.385), (0.139, 0.233)), (0.62, 0.99, 0.65), 69, 86
    ),
    ("fr079", "default:1"): Cpp(
        5.41, ((0.032, 0.024), (0.043, 0.031), (0.034, 0.026)), (0.58, 0.57, 0.58), 126, 120
    ),
    ("csail", "default:1"): Cpp(
        14.6, ((0.040, 0.054), (0.068, 0.046), (0.042, 0.054)), (0.71, 2.58, 0.81), 125, 78
    ),
    ("infinite-corridor", "default:1"): Cpp(
        114, ((0.068, 0.062), (11.8, 11.6), (2.80, 7.47)), (0.60, 16.0, 4.16), 75, 186
    ),
    ("seattle", "default:1"): Cpp(
        2.52, ((0.027, 0.020), (0.029, 0.019), (0.027, 0.020)), (0.33, 0.24, 0.30), 123, 68
    ),
    ("intel", "hard:7"): Cpp(
        37.5, ((0.045, 0.041), (0.055, 0.048), (0.050, 0.044)), (0.69, 0.61, 0.66), 70, 67
    ),
    ("aces", "hard:7"): Cpp(
        9.83, ((0.068, 0.058), (1.59, 1.15), (0.310, 0.728)), (0.63, 1.41, 0.76), 70, 81
    ),
}

PARAMS = ["maxUrange=49.9", "maxRange=49.9", "linearUpdate=0", "angularUpdate=0"]


def find_shared(arg: str | None) -> Path:
    for cand in (arg, SHARED, Path("/work/shared")):
        if cand and (Path(cand) / "tools" / "slam_bench.py").is_file():
            return Path(cand)
    raise SystemExit("cannot find shared/ (pass --shared)")


def parse_odom(text: str) -> tuple[str, int]:
    """``profile:seed`` (``default:1``, ``hard:7``) of a ``slam_bench.py make`` log."""
    profile, sep, seed = text.partition(":")
    if not sep or profile not in ("default", "hard") or not seed.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected default:SEED or hard:SEED")
    return profile, int(seed)


def make_bench(shared: Path, name: str, odom: str, work: Path) -> Path:
    """The benchmark log of a dataset with one odometry variant, made once (cached)."""
    profile, seed = parse_odom(odom)
    stem = f"{name}-{profile}-s{seed}"
    clf = work / f"{stem}.clf"
    if not clf.is_file():
        src = shared / "datasets" / "carmen" / DATASETS[name]
        subprocess.run(
            [sys.executable, str(shared / "tools" / "slam_bench.py"), "make", str(src), str(work),
             "--seed", str(seed), "--profile", profile, "--name", stem],
            check=True,
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
    return clf


def run_slam(clf: Path, out: Path, particles: int, seed: int, params: list[str]) -> dict[str, Any]:
    """Run the offline SLAM in a child process; wall time and peak RSS of that process."""
    cmd = [sys.executable, "-m", "robotd.slam.offline", "--log", str(clf), "--out", str(out),
           "--particles", str(particles), "--seed", str(seed), "--no-progress"]  # fmt: skip
    for p in params:
        cmd += ["--param", p]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"slam failed ({proc.returncode}): {err[-2000:]}")
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    summary["process_wall_s"] = wall
    summary["process_cpu_s"] = usage.ru_utime + usage.ru_stime
    summary["child_peak_rss_mb"] = usage.ru_maxrss / 1024.0
    return summary


def evaluate(shared: Path, poses: Path, relations: Path) -> dict[str, Any]:
    res = subprocess.run(
        [sys.executable, str(shared / "tools" / "slam_bench.py"), "eval", str(poses),
         str(relations), "--json"],
        check=True,
        capture_output=True,
        text=True,
    )  # fmt: skip
    out: dict[str, Any] = json.loads(res.stdout)
    return out


def loadavg() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def fmt_pair(mean: float, std: float) -> str:
    return f"{mean:.3f}±{std:.3f}"


SIM_SCENES = ["chair_and_box", "chair_and_box_symmetric", "room", "dense", "square4", "round_box"]


def shipped_calibration_s() -> float:
    """How long the shipped base stands to calibrate its gyro before a mission departs."""
    from robotd.config import load_config

    return load_config(ROOT / "configs" / "lyon.yaml").devices.base.gyro_calibration_s


def slam_settings(which: str) -> dict[str, Any]:
    if which == "sim":
        from tests.slam.support_world import BENCH_SLAM

        return {"particles": 30, **BENCH_SLAM}
    shipped: dict[str, Any] = yaml.safe_load((ROOT / "configs" / "lyon.yaml").read_text())["slam"]
    return shipped


def run_sim(
    scene: str, seed: int, settings: dict[str, Any], robots: int, duration: float, stand: float
) -> list[dict[str, float]]:
    """One simulated mission, departing after ``stand`` s; per robot the SLAM pose errors
    and the filter's CPU time."""
    from robotd.config import RobotConfig
    from robotd.slam.config import SlamConfig
    from robotd.slam.frontend import SlamFrontEnd
    from tests.slam.support_world import WorldRobots, run_slam

    world = WorldRobots(scene, robots, seed=seed, stand_s=stand)
    fronts = [
        SlamFrontEnd(RobotConfig(name=name, slam=SlamConfig(**settings, seed=seed)))
        for name in world.world.names
    ]
    out = []
    for run in run_slam(world, fronts, duration):
        out.append(
            {
                "trans_mean": statistics.fmean(run.trans),
                "trans_max": max(run.trans),
                "rot_mean": statistics.fmean(run.rot_deg),
                "rot_max": max(run.rot_deg),
                "updates": float(run.updates),
                "ms_per_update": 1000.0 * run.cpu_s / max(run.updates - 1, 1),
            }
        )
    return out


def main_sim(args: argparse.Namespace) -> int:
    settings = slam_settings(args.settings)
    for item in args.set:
        key, _, value = item.partition("=")
        settings[key] = yaml.safe_load(value)
    if args.particles is not None:
        settings["particles"] = args.particles
    print(f"# robotd slam bench, simulated rooms, settings {args.settings}: {settings}")
    print(
        f"# {args.robots} robots, {args.duration:.0f} s of robot time per mission, "
        f"departing after {args.stand:g} s standing"
    )
    keys = ("trans_mean", "trans_max", "rot_mean", "rot_max", "ms_per_update")
    print(f"{'scene':<24} {'seed':>4} {'robot':>5} " + " ".join(f"{k:>13}" for k in keys))
    per_scene: dict[str, list[dict[str, float]]] = {}
    for scene in args.scenes:
        for seed in args.sim_seeds:
            before = loadavg()
            rows = run_sim(scene, seed, settings, args.robots, args.duration, args.stand)
            for i, row in enumerate(rows):
                print(
                    f"{scene:<24} {seed:>4} {i:>5} "
                    + " ".join(f"{row[k]:>13.3f}" for k in keys)
                    + f"   load {before} -> {loadavg()}",
                    flush=True,
                )
            per_scene.setdefault(scene, []).extend(rows)
    print()
    print("per scene: median over robots and seeds (max of the maxima); targets: mean error")
    print("<= 0.05 m, heading error <= 3 deg")
    print(f"{'scene':<24} {'trans mean':>10} {'trans max':>10} {'rot mean':>9} {'rot max':>9}")
    for scene, rows in per_scene.items():
        med = statistics.median
        print(
            f"{scene:<24} {med(r['trans_mean'] for r in rows):>10.3f}"
            f" {max(r['trans_max'] for r in rows):>10.3f}"
            f" {med(r['rot_mean'] for r in rows):>9.2f} {max(r['rot_max'] for r in rows):>9.2f}"
        )
    return 0


def git_state() -> str:
    """The commit the runs were made with (``+dirty`` when the tree has changes)."""
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()  # fmt: skip
    if not head:  # an exported tree (git archive): its ROOT names the commit
        return f"none ({ROOT.name})"
    dirty = subprocess.run(["git", "status", "--porcelain", "robotd"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    return head + ("+dirty" if dirty else "")


def odom_loop_error(shared: Path, clf: Path) -> float:
    """The odometry-only loop error of a benchmark log (how hard its odometry is), cached."""
    cache = clf.with_suffix(".odom.json")
    if not cache.is_file():
        cache.write_text(json.dumps(evaluate(shared, clf, clf.with_suffix(".relations"))))
    return float(json.loads(cache.read_text())["loop"]["trans_m"]["mean"])


def log_run(
    shared: Path,
    clf: Path,
    particles: int,
    seed: int,
    work: Path,
    reuse: bool,
    params: list[str],
) -> dict[str, Any]:
    """One filter run on a benchmark log, scored; saved as run.json beside its outputs.

    With ``reuse`` a saved run is read instead, so a long table can be made in several short
    runs (one per log) on a shared machine; each run says which commit it was made with.
    """
    out = work / f"{clf.stem}-p{particles}-f{seed}"
    saved = out / "run.json"
    if reuse and saved.is_file():
        run: dict[str, Any] = json.loads(saved.read_text())
        run["reused"] = True
        return run
    before = loadavg()
    summary = run_slam(clf, out, particles, seed, params)
    scores = evaluate(shared, out / "trajectory.txt", clf.with_suffix(".relations"))
    run = {
        "summary": summary,
        "scores": scores,
        "ms": 1000.0 * summary["process_wall_s"] / summary["processed"],
        "cpu_ms": 1000.0 * summary["process_cpu_s"] / summary["processed"],
        "load": [before, loadavg()],
        "commit": git_state(),
    }
    saved.write_text(json.dumps(run, indent=1) + "\n")
    run["reused"] = False
    return run


def trans(run: dict[str, Any], kind: str) -> float:
    return float(run["scores"][kind]["trans_m"]["mean"])


def verdict(all_m: float, loop_m: float, ms: float, cpp: Cpp) -> str:
    """Error target: all and loop error <= C++; time target: ms/scan <= C++."""
    worse = [k for k, ours, ref in (("all", all_m, cpp.trans[2][0]), ("loop", loop_m,
             cpp.trans[1][0])) if ours > ref]  # fmt: skip
    err = "err ok" if not worse else "err WORSE " + "+".join(worse)
    tim = "time ok" if ms <= cpp.ms else f"time x{ms / cpp.ms:.2f}"
    return f"{err}, {tim}"


def main_logs(args: argparse.Namespace) -> int:
    shared = find_shared(args.shared)
    args.work.mkdir(parents=True, exist_ok=True)
    odoms = [f"{p}:{s}" for p, s in args.odom + args.where_cpp]
    where_cpp = {f"{p}:{s}" for p, s in args.where_cpp}
    params = PARAMS + args.set
    print(f"# robotd slam bench, {args.particles} particles, params {' '.join(params)}")
    print(f"# logs {' '.join(args.logs)}; odometry {' '.join(odoms)}; filter seeds "
          f"{' '.join(map(str, args.seeds))}; commit {git_state()}")  # fmt: skip
    print(f"# {os.cpu_count()} CPUs shared with other users; load average (1/5/15 min) per run")
    rows = []
    for name in args.logs:
        for odom in odoms:
            if odom in where_cpp and (name, odom) not in CPP:
                continue
            clf = make_bench(shared, name, odom, args.work)
            runs = []
            for seed in args.seeds:
                run = log_run(shared, clf, args.particles, seed, args.work, args.reuse, params)
                s = run["summary"]
                print(
                    f"{name} {odom} filter seed {seed}: trans local/loop/all"
                    f" {trans(run, 'local'):.3f}/{trans(run, 'loop'):.3f}/{trans(run, 'all'):.3f}"
                    f" m, {run['ms']:.0f} ms/scan (process wall), {run['cpu_ms']:.0f} (CPU),"
                    f" {s['ms_per_processed_scan']:.0f} (filter), {s['child_peak_rss_mb']:.0f} MB,"
                    f" {s.get('strayed_updates', '-')} updates with strayed matches,"
                    f" load {run['load'][0]} -> {run['load'][1]}, commit {run['commit']}"
                    + (" (saved run)" if run["reused"] else ""),
                    flush=True,
                )
                runs.append(run)
            rows.append((name, odom, odom_loop_error(shared, clf), runs))
    print()
    print("median over filter seeds; C++ gmapping: shared/datasets/README.md, 'The anchor'")
    print("(median over its seeds 1-3). Rows without a C++ figure are judged against C++ on the")
    print("same log with odometry default:1 (marked 'vs d:1'). Targets: all and loop error <= C++,")
    print("process wall ms/scan <= C++.")
    print(
        f"{'log':<17} {'odom':<9} {'odo loop':>8} {'all m':>6} {'C++':>6} {'loop m':>6} {'C++':>6}"
        f" {'rot°':>5} {'C++':>5} {'ms':>4} {'C++':>4} {'filt':>4} {'MB':>4} {'C++':>4}"
        f"  verdict; per seed all m"
    )
    med = statistics.median
    for name, odom, odo_loop, runs in rows:
        all_m = med(trans(r, "all") for r in runs)
        loop_m = med(trans(r, "loop") for r in runs)
        rot = med(r["scores"]["all"]["rot_deg"]["mean"] for r in runs)
        ms = med(r["ms"] for r in runs)
        filt = med(r["summary"]["ms_per_processed_scan"] for r in runs)
        rss = max(r["summary"]["child_peak_rss_mb"] for r in runs)
        cpp = CPP.get((name, odom))
        ref = cpp or CPP.get((name, "default:1"))
        if cpp is not None:
            c = f"{cpp.trans[2][0]:>6.3f} {loop_m:>6.3f} {cpp.trans[1][0]:>6.3f} {rot:>5.2f}"
            c += f" {cpp.rot[2]:>5.2f} {ms:>4.0f} {cpp.ms:>4.0f} {filt:>4.0f} {rss:>4.0f}"
            c += f" {cpp.rss:>4.0f}"
        else:
            c = f"{'-':>6} {loop_m:>6.3f} {'-':>6} {rot:>5.2f} {'-':>5} {ms:>4.0f} {'-':>4}"
            c += f" {filt:>4.0f} {rss:>4.0f} {'-':>4}"
        v = "no C++ figure" if ref is None else verdict(all_m, loop_m, ms, ref)
        if cpp is None and ref is not None:
            v = "vs d:1 " + v
        seeds = ",".join(f"{trans(r, 'all'):.3f}" for r in runs)
        print(f"{name:<17} {odom:<9} {odo_loop:>8.2f} {all_m:>6.3f} {c}  {v}; {seeds}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", nargs="+", choices=sorted(DATASETS), default=DEFAULT_LOGS)
    parser.add_argument(
        "--odom",
        nargs="+",
        type=parse_odom,
        default=[("default", 1)],
        metavar="PROFILE:SEED",
        help="odometry variants (slam_bench.py make --profile P --seed S), e.g. default:1 hard:7",
    )
    parser.add_argument(
        "--where-cpp",
        nargs="+",
        type=parse_odom,
        default=[],
        metavar="PROFILE:SEED",
        help="odometry variants run only on the logs with C++ figures for them (hard:7)",
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2], help="filter seeds")
    parser.add_argument("--reuse", action="store_true", help="read saved runs of --work")
    parser.add_argument("--particles", type=int, default=None, help="default 30")
    parser.add_argument("--shared", default=None, help="path of shared/ (auto-detected)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/robotd-slam-bench"))
    parser.add_argument("--sim", action="store_true", help="simulated rooms instead of logs")
    parser.add_argument("--scenes", nargs="+", default=SIM_SCENES)
    parser.add_argument("--sim-seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--settings", choices=("sim", "shipped"), default="sim")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change one SLAM setting (repeatable; with the logs, give each variant its --work)",
    )
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--duration", type=float, default=110.0, help="robot seconds")
    parser.add_argument(
        "--stand",
        type=float,
        default=None,
        help="seconds the robots stand before they depart (default: the shipped base's "
        "gyro_calibration_s, plus the second the gyro's bias takes to settle and fill its "
        "last block, as the daemon's planner waits; 0: depart at once, as before 23 Dec 2026)",
    )
    args = parser.parse_args()
    if args.sim:
        if args.stand is None:
            args.stand = shipped_calibration_s() + 1.0
        return main_sim(args)
    if args.particles is None:
        args.particles = 30
    return main_logs(args)


if __name__ == "__main__":
    raise SystemExit(main())
