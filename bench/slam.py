"""Benchmark robotd's SLAM: real-scan logs against the C++ gmapping, and simulated rooms.

Logs (default): for each dataset, ``shared/tools/slam_bench.py make <log> --seed 1`` (once,
cached), then ``python -m robotd.slam.offline`` with 30 particles, maxUrange = maxRange = 49.9,
linearUpdate = angularUpdate = 0 (as the C++ run) for each filter seed, then
``slam_bench.py eval --json``. Prints per dataset the median over seeds of the relation
errors (mean +- std, local / loop / all), the wall time of the whole process per processed
scan, the filter's own time per scan, and the child's peak RSS, next to the C++ figures of
shared/datasets/README.md (same benchmark, same machine, 30 particles, seeds 1-3).

The machine is shared: the load average before and after each run is printed with it, and
timings under load are inflated.

    .venv/bin/python bench/slam.py                       # intel, aces, fr079 x seeds 1-3
    .venv/bin/python bench/slam.py --datasets intel --seeds 1

Simulated rooms (``--sim``): robotd.sim's world with its lidar, Kobuki and gyro noise, read
through the drivers' byte codecs and driven round the circle (tests/slam/support_world.py), each
robot's SLAM fed exactly as the plugin feeds it (:class:`~robotd.slam.frontend.SlamFrontEnd`),
faster than real time. Per robot: the error of the pose SLAM published at every scan
against the truth (mean and max, translation and heading, as ``robotd sim``'s report),
and the filter's CPU time per update; then medians over robots and seeds per scene.
``--settings sim`` uses the SLAM settings ``robotd sim`` writes into its robots' configs,
``shipped`` those of configs/lyon.yaml.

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
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent.parent / "shared" if (ROOT.parent.parent / "shared").is_dir() else None

DATASETS = {
    "intel": "intel-corrected.log.gz",
    "aces": "aces-corrected.log.gz",
    "fr079": "freiburg-079-corrected.log.gz",
}

# shared/datasets/README.md, "The anchor": C++ gmapping, 30 particles, median over seeds 1-3.
CPP: dict[str, dict[str, Any]] = {
    "intel": {
        "trans": ((0.042, 0.032), (0.048, 0.037), (0.045, 0.033)),
        "rot": (0.70, 0.60, 0.66),
        "ms": 67,
        "rss": 71,
    },
    "aces": {
        "trans": ((0.066, 0.056), (0.525, 0.385), (0.139, 0.233)),
        "rot": (0.62, 0.99, 0.65),
        "ms": 69,
        "rss": 86,
    },
    "fr079": {
        "trans": ((0.032, 0.024), (0.043, 0.031), (0.034, 0.026)),
        "rot": (0.58, 0.57, 0.58),
        "ms": 126,
        "rss": 120,
    },
}

PARAMS = ["maxUrange=49.9", "maxRange=49.9", "linearUpdate=0", "angularUpdate=0"]


def find_shared(arg: str | None) -> Path:
    for cand in (arg, SHARED, Path("/work/shared")):
        if cand and (Path(cand) / "tools" / "slam_bench.py").is_file():
            return Path(cand)
    raise SystemExit("cannot find shared/ (pass --shared)")


def make_bench(shared: Path, name: str, work: Path) -> Path:
    """The benchmark log of a dataset (odometry seed 1, default profile), made once."""
    src = shared / "datasets" / "carmen" / DATASETS[name]
    stem = DATASETS[name].replace("-corrected.log.gz", "") + "-default-s1"
    clf = work / f"{stem}.clf"
    if not clf.is_file():
        subprocess.run(
            [sys.executable, str(shared / "tools" / "slam_bench.py"), "make", str(src), str(work),
             "--seed", "1"],
            check=True,
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
    return clf


def run_slam(clf: Path, out: Path, particles: int, seed: int) -> dict[str, Any]:
    """Run the offline SLAM in a child process; wall time and peak RSS of that process."""
    cmd = [sys.executable, "-m", "robotd.slam.offline", "--log", str(clf), "--out", str(out),
           "--particles", str(particles), "--seed", str(seed), "--no-progress"]  # fmt: skip
    for p in PARAMS:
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


# What ``robotd sim`` writes into its robots' configs (robotd/sim/fleet_files.py).
SIM_SETTINGS: dict[str, Any] = {
    "particles": 30,
    "maxUrange": 5.5,
    "maxRange": 12.0,
    "linearUpdate": 0.15,
    "angularUpdate": 0.15,
    "map_update_interval": 2.0,
    "xmin": -6.0,
    "ymin": -6.0,
    "xmax": 6.0,
    "ymax": 6.0,
}
SIM_SCENES = ["chair_and_box", "chair_and_box_symmetric", "room", "dense", "square4", "round_box"]


def slam_settings(which: str) -> dict[str, Any]:
    if which == "sim":
        return dict(SIM_SETTINGS)
    shipped: dict[str, Any] = yaml.safe_load((ROOT / "configs" / "lyon.yaml").read_text())["slam"]
    return shipped


def run_sim(
    scene: str, seed: int, settings: dict[str, Any], robots: int, duration: float
) -> list[dict[str, float]]:
    """One simulated mission; per robot the SLAM pose errors and the filter's CPU time."""
    from robotd.config import RobotConfig
    from robotd.slam.config import SlamConfig
    from robotd.slam.frontend import SlamFrontEnd
    from tests.slam.support_world import WorldRobots, run_slam

    world = WorldRobots(scene, robots, seed=seed)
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
    if args.particles is not None:
        settings["particles"] = args.particles
    print(f"# robotd slam bench, simulated rooms, settings {args.settings}: {settings}")
    print(f"# {args.robots} robots, {args.duration:.0f} s of robot time per mission")
    keys = ("trans_mean", "trans_max", "rot_mean", "rot_max", "ms_per_update")
    print(f"{'scene':<24} {'seed':>4} {'robot':>5} " + " ".join(f"{k:>13}" for k in keys))
    per_scene: dict[str, list[dict[str, float]]] = {}
    for scene in args.scenes:
        for seed in args.sim_seeds:
            before = loadavg()
            rows = run_sim(scene, seed, settings, args.robots, args.duration)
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", nargs="+", choices=sorted(DATASETS), default=list(DATASETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--particles", type=int, default=None, help="default 30")
    parser.add_argument("--shared", default=None, help="path of shared/ (auto-detected)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/robotd-slam-bench"))
    parser.add_argument("--sim", action="store_true", help="simulated rooms instead of logs")
    parser.add_argument("--scenes", nargs="+", default=SIM_SCENES)
    parser.add_argument("--sim-seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--settings", choices=("sim", "shipped"), default="sim")
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--duration", type=float, default=110.0, help="robot seconds")
    args = parser.parse_args()
    if args.sim:
        return main_sim(args)
    if args.particles is None:
        args.particles = 30
    shared = find_shared(args.shared)
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"# robotd slam bench, {args.particles} particles, params {' '.join(PARAMS)}")
    print(f"# {os.cpu_count()} CPUs shared with other users; load average shown per run")
    rows = []
    for name in args.datasets:
        clf = make_bench(shared, name, args.work)
        relations = clf.with_suffix(".relations")
        runs = []
        for seed in args.seeds:
            before = loadavg()
            out = args.work / f"{name}-p{args.particles}-s{seed}"
            summary = run_slam(clf, out, args.particles, seed)
            scores = evaluate(shared, out / "trajectory.txt", relations)
            after = loadavg()
            ms_proc = 1000.0 * summary["process_wall_s"] / summary["processed"]
            cpu_proc = 1000.0 * summary["process_cpu_s"] / summary["processed"]
            runs.append((summary, scores, ms_proc, cpu_proc))
            t = [scores[k]["trans_m"]["mean"] for k in ("local", "loop", "all")]
            print(
                f"{name} seed {seed}: trans local/loop/all {t[0]:.3f}/{t[1]:.3f}/{t[2]:.3f} m,"
                f" {ms_proc:.0f} ms/scan (process wall), {cpu_proc:.0f} ms/scan (process CPU),"
                f" {summary['ms_per_processed_scan']:.0f} ms/scan (filter),"
                f" {summary['child_peak_rss_mb']:.0f} MB, load {before} -> {after}",
                flush=True,
            )
        rows.append((name, runs))
    print()
    print("median over seeds of each figure; C++ gmapping from shared/datasets/README.md")
    header = (
        f"{'bench':<6} {'who':<8} {'trans local':>12} {'trans loop':>12} {'trans all':>12}"
        f" {'rot l/lp/all deg':>17} {'ms/scan':>8} {'cpu ms':>7} {'filter':>7} {'RSS MB':>7}"
    )
    print(header)
    for name, runs in rows:
        med = statistics.median
        trans = [
            fmt_pair(
                med(r[1][k]["trans_m"]["mean"] for r in runs),
                med(r[1][k]["trans_m"]["std"] for r in runs),
            )
            for k in ("local", "loop", "all")
        ]
        rot = "/".join(f"{med(r[1][k]['rot_deg']['mean'] for r in runs):.2f}"
                       for k in ("local", "loop", "all"))  # fmt: skip
        ms = med(r[2] for r in runs)
        cpu = med(r[3] for r in runs)
        filt = med(r[0]["ms_per_processed_scan"] for r in runs)
        rss = max(r[0]["child_peak_rss_mb"] for r in runs)
        print(
            f"{name:<6} {'robotd':<8} {trans[0]:>12} {trans[1]:>12} {trans[2]:>12} {rot:>17}"
            f" {ms:>8.0f} {cpu:>7.0f} {filt:>7.0f} {rss:>7.0f}"
        )
        c = CPP[name]
        ct = [fmt_pair(*p) for p in c["trans"]]
        crot = "/".join(f"{v:.2f}" for v in c["rot"])
        print(
            f"{'':<6} {'C++':<8} {ct[0]:>12} {ct[1]:>12} {ct[2]:>12} {crot:>17}"
            f" {c['ms']:>8.0f} {'':>7} {'':>7} {c['rss']:>7.0f}"
        )
        all_ratio = med(r[1]["all"]["trans_m"]["mean"] for r in runs) / c["trans"][2][0]
        per_seed = ", ".join(f"{r[1]['all']['trans_m']['mean']:.3f}" for r in runs)
        print(
            f"{'':<6} {'ratio':<8} all-relations trans error {all_ratio:.2f}x C++ (target <= 1),"
            f" time {ms / c['ms']:.2f}x (target <= 1.5), per seed all:"
            f" {per_seed}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
