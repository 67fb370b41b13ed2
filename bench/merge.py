"""Map-merge benchmark (§3.3): cycle time against a dense implementation, and accuracy.

    .venv/bin/python bench/merge.py [--cases DIR] [--repeats 5] [--dense-cases 12]
                                    [--held DIR ...] [--sim RUN_DIR ...]

* time: the full three-robot cycle (three orders of eq. 3.10, two alignments each, coarse
  1° + fine 0.1°, symmetry evidence, whole-map verification and polish) on the dev cases
  with three robots, median per case, for both profiles (``robotd`` and the report's method
  as printed, ``report``); in the same run the same cycle with a straightforward dense
  alignment (the whole ROI image rotated with numpy for every angle) on a subset, and the
  ratio of the two medians. The machine is shared: figures are noisy.
* accuracy, both profiles side by side: false accepts, true-accept rate and rotation error
  on the dev cases (unpacked into a cache dir when absent), split into a tuning half (arc
  levels 5/20/45°) and a held-out half (10/30/60°), with ablations of robotd's additions;
  on case folders written by ``python -m robotd.merge.cases`` (``--held``, per family and
  robot count); and on rooms with 180°, 120° and 90° symmetry generated here.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tarfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robotd.frames import wrap_angle
from robotd.merge.cases import ROOM_OBJECTS, Case, load_cases, room_cases
from robotd.merge.config import MergeConfig
from robotd.merge.grid import FREE, OCC, GridMap
from robotd.merge.merger import Merger
from robotd.merge.params import MergeParams, params_from
from robotd.merge.raster import on_canvas
from robotd.merge.similarity import Candidate, Prepared
from robotd.merge.verify import merge, warm_up
from robotd.messages import OccupancyGrid, SceneCenter
from robotd.record.reader import read_messages
from robotd.sim.truth import read_truth

TARBALL = Path("/work/shared/merge-cases/dev-cases.tar.gz")
TOL_DEG = 2.0
TUNE_ARCS = {5, 20, 45}
SHOULD_MERGE = ("positive", "sim")
"""Labels of cases whose correct accept is a true accept (a simulated mission's maps are
labelled "sim": the truth is known, whether they hold enough evidence is not)."""


def ensure_cases(folder: Path, tarball: Path) -> Path:
    """The dev cases, unpacked from the tarball into ``folder`` on first use."""
    if not any(folder.glob("*/truth.json")):
        folder.mkdir(parents=True, exist_ok=True)
        print(f"unpacking {tarball} into {folder}", file=sys.stderr)
        with tarfile.open(tarball) as tar:
            tar.extractall(folder, filter="data")
    return folder


def symmetric_room_cases(seed: int) -> list[Case]:
    """Rooms with 180°, 120° and 90° symmetry about the centre (robotd.merge.cases), with
    and without asymmetric objects, 2 and 3 robots, all arc levels: negatives without
    objects, positives where every robot sees the objects."""
    return [
        c
        for kind in ("sym2", "sym3", "sym4")
        for robots in (3, 2)
        for objects in ROOM_OBJECTS
        for c in room_cases(kind, objects, robots, seed)
    ]


def sim_cases(run: Path, every: int) -> list[Case]:
    """Three-robot cases from a ``robotd sim`` output folder: at every ``every``-th map
    update of the first robot, the newest map of each robot with its clicked centre, and
    the true rotations from the world's truth log. The label is "sim": a case counts as a
    false accept when accepted more than 2° off, and as a true accept when accepted within."""
    truth = read_truth(run / "truth.jsonl")
    robots = truth.header["robots"]
    assert isinstance(robots, list)
    names = [str(r["name"]) for r in robots]
    maps: dict[str, list[OccupancyGrid]] = {}
    centres: dict[str, SceneCenter] = {}
    for name in names:
        maps[name] = []
        paths = sorted((run / name / "state" / "recordings").glob("*.mcap"))
        stream = read_messages(paths, {"map", "center"})
        for item in stream:
            if isinstance(item.msg, OccupancyGrid):
                maps[name].append(item.msg)
            elif isinstance(item.msg, SceneCenter) and name not in centres:
                centres[name] = item.msg
        for line in stream.damage():
            print(f"{name}'s recording: {line}")
    out: list[Case] = []
    for k, ref in enumerate(maps[names[0]][::every]):
        latest = [max((g for g in maps[n] if g.stamp <= ref.stamp), key=lambda g: g.stamp,
                      default=None) for n in names]  # fmt: skip
        if any(g is None for g in latest) or any(n not in centres for n in names):
            continue
        case = [
            GridMap.from_occupancy(g, (centres[n].x, centres[n].y), n)
            for g, n in zip(latest, names, strict=True)
            if g is not None
        ]
        rot = {n: math.degrees(truth.merge_angle(0, i)) for i, n in enumerate(names) if i}
        out.append(Case(f"{run.name}_{k:03d}", case, {"rotations_deg": rot, "label": "sim"}))
    return out


def judge(truth: dict[str, Any], accepted: bool, rotations: dict[str, float]) -> tuple[str, float]:
    rot = truth["rotations_deg"]
    assert isinstance(rot, dict)
    err = max(abs(math.degrees(wrap_angle(math.radians(rotations[k] - v)))) for k, v in rot.items())
    label = truth["label"]
    if not accepted:
        return {"positive": "MISS", "negative": "CR"}.get(str(label), "REJ"), err
    if err > TOL_DEG:
        return "FA", err
    return ("TA" if label in SHOULD_MERGE else "OK"), err


def evaluate(cases: list[Case], params: MergeParams) -> dict[str, float]:
    outcomes, errs, ms = [], [], []
    for case in cases:
        out = merge(case.maps, params)
        oc, err = judge(
            case.truth, out.accepted, {k: math.degrees(v) for k, v in out.rotations.items()}
        )
        outcomes.append(oc)
        ms.append(out.compute_ms)
        if oc == "TA":
            errs.append(err)
    pos = sum(1 for c in cases if c.truth["label"] in SHOULD_MERGE)
    return {
        "cases": len(cases),
        "positives": pos,
        "FA": outcomes.count("FA"),
        "TA": outcomes.count("TA"),
        "ta_rate": outcomes.count("TA") / max(pos, 1),
        "err_med_deg": statistics.median(errs) if errs else math.nan,
        "err_max_deg": max(errs) if errs else math.nan,
        "ms_med": statistics.median(ms),
    }


class DenseMerger(Merger):
    """The same cycle with the straightforward alignment: B's whole ROI image rotated for
    every angle (numpy, nearest cell), ω̃ counted over all ROI cells."""

    def align(self, a: Prepared, b: Prepared) -> Candidate:
        p = self.p
        res = a.map.resolution
        half_cells = math.ceil(p.roi_size / 2 / res)
        roi_a = on_canvas(a.map, half_cells, res, 0.0, (0.0, 0.0))
        ao, af = roi_a == OCC, roi_a == FREE
        n = 2 * half_cells
        x = (np.arange(n) + 0.5 - half_cells) * res
        px, py = np.meshgrid(x, x)
        cx, cy = b.map.center_cells()
        codes = b.map.codes

        def score(theta: float) -> float:
            c, s = math.cos(theta), math.sin(theta)
            col = np.floor(cx + (c * px + s * py) / b.map.resolution).astype(np.int64)
            row = np.floor(cy + (-s * px + c * py) / b.map.resolution).astype(np.int64)
            ok = (row >= 0) & (row < codes.shape[0]) & (col >= 0) & (col < codes.shape[1])
            img = np.zeros(px.shape, np.uint8)
            img[ok] = codes[row[ok], col[ok]]
            bo = img == OCC
            agr = np.count_nonzero(ao & bo)
            dis = np.count_nonzero(ao & (img == FREE)) + np.count_nonzero(af & bo)
            return agr / (agr + dis) if agr + dis else 0.0

        coarse = np.arange(0.0, 2 * math.pi - 1e-9, p.coarse_step)
        best = float(coarse[int(np.argmax([score(t) for t in coarse]))])
        k = round(p.fine_span / p.fine_step)
        fine = best + p.fine_step * np.arange(-k, k + 1)
        sc = [score(float(t)) for t in fine]
        i = int(np.argmax(sc))
        return Candidate(float(fine[i]), sc[i])


def tune_thresholds(
    train: list[Case], test: list[Case], base: MergeParams
) -> tuple[MergeParams, dict[str, float], dict[str, float]]:
    """Grid-search ν_min, n_min, flip_min on ``train`` (no false accept, then most true
    accepts, then the strictest), and score the choice on ``test``."""
    best: tuple[tuple[bool, int, float, int, int], MergeParams, dict[str, float]] | None = None
    for nu in (0.30, 0.35, 0.40, 0.45, 0.50):
        for n in (50, 100, 150):
            for f in (4, 8, 12):
                p = replace(base, nu_min=nu, n_min=n, flip_min=f)
                r = evaluate(train, p)
                key = (r["FA"] == 0, int(r["TA"]), nu, n, f)
                if best is None or key > best[0]:
                    best = (key, p, r)
    assert best is not None
    return best[1], best[2], evaluate(test, best[1])


def time_cycles(
    cases: list[Case], params: MergeParams, repeats: int, cls: type[Merger] = Merger
) -> tuple[list[float], list[float], list[float]]:
    """Median per case of: the whole cycle incl. map preparation, the cycle with the maps
    prepared (wall clock), and the latter in process CPU time (less hurt by other jobs)."""
    full, prepared, cpu = [], [], []
    for case in cases:
        f, p, c = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            m = cls(case.maps, params)
            t1 = time.perf_counter()
            c0 = time.process_time()
            m.run()
            c1 = time.process_time()
            t2 = time.perf_counter()
            f.append((t2 - t0) * 1e3)
            p.append((t2 - t1) * 1e3)
            c.append((c1 - c0) * 1e3)
        full.append(statistics.median(f))
        prepared.append(statistics.median(p))
        cpu.append(statistics.median(c))
    return full, prepared, cpu


def line(name: str, r: dict[str, float]) -> str:
    return (
        f"{name:34s} cases={r['cases']:3.0f} pos={r['positives']:3.0f} FA={r['FA']:2.0f} "
        f"TA={r['TA']:3.0f} TA-rate={r['ta_rate']:.3f} err_med={r['err_med_deg']:.2f}° "
        f"err_max={r['err_max_deg']:.2f}° ms_med={r['ms_med']:.1f}"
    )


def profiles() -> dict[str, MergeParams]:
    """The two profiles of merge.profile, and robotd's with one addition off at a time."""
    ours = params_from(MergeConfig())
    return {
        "robotd": ours,
        "report": params_from(MergeConfig(profile="report")),
        "robotd, no translation": replace(ours, translation=0.0),
        "robotd, no polish": replace(ours, polish=False),
        "robotd, no symmetry vote": replace(ours, symmetry_vote=False),
        "robotd, no local rivals": replace(ours, local_rivals=False),
        "robotd, hough": replace(ours, method="hough"),
    }


def by_family(cases: list[Case]) -> dict[str, list[Case]]:
    """Cases grouped by family and robot count (real/3, symmetric/2, ...)."""
    out: dict[str, list[Case]] = {}
    for c in cases:
        out.setdefault(f"{c.truth.get('family', '?')}/{len(c.maps)}", []).append(c)
    return dict(sorted(out.items()))


def print_timing(title: str, cases: list[Case], params: MergeParams, repeats: int) -> float:
    full, prep, cpu = time_cycles(cases, params, repeats)
    print(f"{title}: {len(cases)} cases x {repeats}: median cycle "
          f"{statistics.median(prep):.2f} ms with maps prepared ({statistics.median(cpu):.2f} ms "
          f"CPU), {statistics.median(full):.2f} ms including map preparation "
          f"(p90 {np.percentile(prep, 90):.2f} / {np.percentile(full, 90):.2f} ms)")  # fmt: skip
    return statistics.median(prep)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=Path, default=Path.home() / ".cache/robotd/merge-cases")
    ap.add_argument("--tarball", type=Path, default=TARBALL)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dense-cases", type=int, default=12)
    ap.add_argument("--rooms-seed", type=int, default=11, help="seed of the symmetric rooms")
    ap.add_argument(
        "--held", type=Path, action="append", default=[],
        help="a folder of cases written by `python -m robotd.merge.cases`: score it too",
    )  # fmt: skip
    ap.add_argument("--tune", action="store_true", help="2-fold threshold tuning (slow)")
    ap.add_argument("--timing-only", action="store_true", help="skip the accuracy runs")
    ap.add_argument(
        "--sim",
        type=Path,
        action="append",
        default=[],
        help="a `robotd sim` output folder: time and score its robots' maps too",
    )
    ap.add_argument("--sim-every", type=int, default=4, help="every n-th map of the first robot")
    args = ap.parse_args()

    variants = profiles()
    params = variants["robotd"]
    cases = load_cases(ensure_cases(args.cases, args.tarball))
    for p in variants.values():
        warm_up(p)  # numba: load the compiled kernels before timing
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores at start")

    print("== cycle time (three robots; machine shared by other jobs: noisy)")
    three = [c for c in cases if len(c.maps) == 3]
    print_timing("ours   (robotd)", three, params, args.repeats)
    print_timing("report (report)", three, variants["report"], args.repeats)
    _, h_prep, h_cpu = time_cycles(three, variants["robotd, hough"], args.repeats)
    print(f"hough  : median cycle {statistics.median(h_prep):.2f} ms prepared "
          f"({statistics.median(h_cpu):.2f} ms CPU)")  # fmt: skip
    step = max(len(three) // args.dense_cases, 1)
    subset = three[::step][: args.dense_cases]
    _, d_prep, d_cpu = time_cycles(subset, params, 1, DenseMerger)
    _, o_prep, o_cpu = time_cycles(subset, params, args.repeats)
    print(f"dense  : {len(subset)} cases: median cycle {statistics.median(d_prep):.1f} ms "
          f"({statistics.median(d_cpu):.1f} ms CPU); ours on the same cases "
          f"{statistics.median(o_prep):.2f} ms ({statistics.median(o_cpu):.2f} ms CPU): ratio "
          f"{statistics.median(d_prep) / statistics.median(o_prep):.0f}x wall, "
          f"{statistics.median(d_cpu) / statistics.median(o_cpu):.0f}x CPU")  # fmt: skip
    for run in args.sim:
        sim = sim_cases(run, args.sim_every)
        if not sim:
            print(f"sim    : {run}: no case (no recording with maps of every robot?)")
            continue
        cells = statistics.median(
            float(sum(int(np.count_nonzero(m.codes == OCC)) for m in c.maps)) for c in sim
        )
        print_timing(f"sim    : {run.name} ({cells:.0f} occupied cells per case)", sim, params,
                     args.repeats)  # fmt: skip
        for name in ("robotd", "robotd, no local rivals", "report"):
            print(line(f"sim {run.name} [{name}]", evaluate(sim, variants[name])))
    print(f"load average {os.getloadavg()[0]:.2f} at the end")

    if args.timing_only:
        return 0
    print("== accuracy on the dev cases (2° tolerance)")
    tune = [c for c in cases if int(c.name.rsplit("_a", 1)[1]) in TUNE_ARCS]
    held = [c for c in cases if int(c.name.rsplit("_a", 1)[1]) not in TUNE_ARCS]
    for name, p in variants.items():
        print(line(f"{name} [all]", evaluate(cases, p)))
        if name == "robotd":
            print(line(f"{name} [tuning half]", evaluate(tune, p)))
            print(line(f"{name} [held-out half]", evaluate(held, p)))

    if args.tune:
        print("== 2-fold tuning of nu_min, n_min, flip_min (train on one half, test on the other)")
        for train_name, train, test in (("tuning", tune, held), ("held-out", held, tune)):
            p, r_train, r_test = tune_thresholds(train, test, params)
            print(f"trained on the {train_name} half: nu_min={p.nu_min} n_min={p.n_min} "
                  f"flip_min={p.flip_min}")  # fmt: skip
            print(line("  train", r_train))
            print(line("  test", r_test))

    for folder in args.held:
        print(f"== accuracy on {folder}, per family / robots, both profiles")
        for family, group in by_family(load_cases(folder)).items():
            for name in ("robotd", "report"):
                print(line(f"{family} [{name}]", evaluate(group, variants[name])))

    print(f"== accuracy on rooms with 180°/120°/90° symmetry (seed {args.rooms_seed})")
    rooms = symmetric_room_cases(args.rooms_seed)
    for kind in ("sym2", "sym3", "sym4"):
        group = [c for c in rooms if c.name.startswith(kind)]
        for name in ("robotd", "report", "robotd, hough"):
            print(line(f"{kind} [{name}]", evaluate(group, variants[name])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
