"""``robotd sim --suite``: the scene library run case by case, scored in one table.

A case is a scene of ``configs/worlds`` with a robot count and a seed, as the scene file's
``suite:`` block declares it; the file also puts the scene in the tuning half (``tune``:
merging, SLAM and navigation may be tuned on it) or the held-out half (``holdout``: only
reported). A selector names cases: ``all``, ``tune``, ``holdout``, a subset named in the
files (``smoke``, the quick default), a scene or a case id (``<scene>-<n>r-s<seed>``); a
comma joins selectors, and ``:K/N`` runs the K-th of N equal parts of what they name.

Each case runs as one ``robotd sim`` mission into ``<out>/<case id>/``. A case whose
``report.json`` is there already is not run again, so an interrupted suite resumes where it
stopped and parts run at different times fill one folder; the table (``suite.md``,
``suite.json``) is rewritten after every case from the reports present.
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robotd.sim.report import score_run
from robotd.sim.scene import WORLDS_DIR, SceneError, load_scene, scene_names

if TYPE_CHECKING:
    from robotd.sim.launcher import Progress

SPLITS = ("tune", "holdout")


@dataclass(frozen=True)
class Case:
    scene: str
    robots: int
    seed: int
    split: str
    subsets: tuple[str, ...]

    @property
    def case_id(self) -> str:
        return f"{self.scene}-{self.robots}r-s{self.seed}"


def library(worlds_dir: Path = WORLDS_DIR) -> list[Case]:
    """Every case the scene files declare, in scene order."""
    cases = []
    for name in scene_names(worlds_dir):
        scene = load_scene(name, worlds_dir)
        if scene.suite is None:
            continue
        for c in scene.suite.cases:
            cases.append(Case(name, c.robots, c.seed, scene.suite.split, c.subsets))
    ids = [c.case_id for c in cases]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise SceneError(f"cases declared twice: {duplicates}")
    return cases


def select(selector: str, cases: list[Case]) -> list[Case]:
    """The cases a selector names (module docstring), in library order."""
    names, _, part = selector.partition(":")
    wanted: set[str] = set()
    for name in names.split(","):
        name = name.strip()
        chosen = {
            c.case_id
            for c in cases
            if name in ("all", c.split, c.scene, c.case_id) or name in c.subsets
        }
        if not chosen:
            known = sorted({"all", *SPLITS, *(s for c in cases for s in c.subsets)})
            raise ValueError(f"--suite {selector!r}: {name!r} names no case (try {known})")
        wanted |= chosen
    picked = [c for c in cases if c.case_id in wanted]
    if part:
        k, sep, n = part.partition("/")
        if not (sep and k.isdigit() and n.isdigit() and 1 <= int(k) <= int(n)):
            raise ValueError(f"--suite {selector!r}: a part is K/N with 1 <= K <= N")
        size = math.ceil(len(picked) / int(n))
        picked = picked[(int(k) - 1) * size : int(k) * size]
    return picked


def case_row(case: Case, report: dict[str, Any] | None, error: str = "") -> dict[str, Any]:
    row: dict[str, Any] = {
        "case": case.case_id,
        "scene": case.scene,
        "split": case.split,
        "robots": case.robots,
        "seed": case.seed,
    }
    if report is not None:
        row.update(report["summary"])
    elif error:
        row["error"] = error
    return row


def _worst(rows: list[dict[str, Any]], key: str) -> float | None:
    return max((r[key] for r in rows if r[key] is not None), default=None)


def _f(value: Any, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def render_table(rows: list[dict[str, Any]]) -> str:
    """One line per case (worst robot for SLAM), and the totals of each half."""
    lines = [
        "| case | half | robots | missions completed | collisions | cycles with a wrong "
        "merge in use | false accepts (of accepted) | SLAM mean m | heading max ° | "
        "first merge s (robots) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        head = f"| {r['case']} | {r['split']} | {r['robots']} |"
        if "missions_completed" not in r:
            lines.append(f"{head} {r.get('error') or 'not run yet'} | | | | | | |")
            continue
        lines.append(
            f"{head} {r['missions_completed']}/{r['robots']} | {r['collisions']} | "
            f"{r['cycles_wrong_in_use']} | {r['false_accepts']} ({r['accepted']}) | "
            f"{_f(r['slam_mean_m'], '.3f')} | {_f(r['slam_heading_max_deg'], '.1f')} | "
            f"{_f(r['first_merge_s'], '.0f')} ({r['robots_merged']}/{r['robots']}) |"
        )
    for split in SPLITS:
        done = [r for r in rows if r["split"] == split and "missions_completed" in r]
        if not done:
            continue
        robots = sum(r["robots"] for r in done)
        lines.append(
            f"| **{split}: {len(done)} cases** | {split} | {robots} | "
            f"{sum(r['missions_completed'] for r in done)}/{robots} | "
            f"{sum(r['collisions'] for r in done)} | "
            f"{sum(r['cycles_wrong_in_use'] for r in done)} | "
            f"{sum(r['false_accepts'] for r in done)} ({sum(r['accepted'] for r in done)}) | "
            f"{_f(_worst(done, 'slam_mean_m'), '.3f')} | "
            f"{_f(_worst(done, 'slam_heading_max_deg'), '.1f')} | |"
        )
    return "\n".join(lines) + "\n"


def read_report(folder: Path) -> dict[str, Any] | None:
    try:
        report = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) and "summary" in report else None


def write_table(out: Path, selector: str, cases: list[Case], errors: dict[str, str]) -> str:
    rows = [case_row(c, read_report(out / c.case_id), errors.get(c.case_id, "")) for c in cases]
    table = render_table(rows)
    (out / "suite.md").write_text(
        f"# robotd sim --suite {selector}\n\nTargets: every mission completed, 0 collisions, "
        "0 cycles with a wrong merge in use, 0 false accepts, SLAM mean error ≤ 0.05 m and "
        "heading error ≤ 3° (issue 15). SLAM columns: the worst robot of the case.\n\n" + table
    )
    (out / "suite.json").write_text(json.dumps(rows, indent=2) + "\n")
    return table


def run_suite(
    selector: str,
    out: Path,
    duration_s: float | None,
    click_sigma_m: float,
    progress: Progress,
) -> int:
    """Run the selected cases not run yet into ``out``; print and write the table."""
    from robotd.sim.launcher import MissionSpec, run_mission

    cases = select(selector, library())
    out.mkdir(parents=True, exist_ok=True)
    errors: dict[str, str] = {}
    todo = [c for c in cases if read_report(out / c.case_id) is None]
    progress.line(
        f"robotd sim --suite {selector}: {len(cases)} cases, {len(cases) - len(todo)} done "
        f"already, out {out}"
    )
    for k, case in enumerate(todo, start=1):
        progress.line(f"[{k}/{len(todo)}] {case.case_id} ({case.split})")
        spec = MissionSpec(
            world=case.scene,
            robots=case.robots,
            duration_s=duration_s,
            out=out / case.case_id,
            seed=case.seed,
            click_sigma_m=click_sigma_m,
        )
        try:
            asyncio.run(run_mission(spec, progress))
        except RuntimeError as exc:
            errors[case.case_id] = f"error: {exc}"
            progress.line(f"{case.case_id}: {exc}")
        write_table(out, selector, cases, errors)
    table = write_table(out, selector, cases, errors)
    print(table, end="")
    progress.line(f"table: {out / 'suite.md'}")
    return 1 if errors else 0


def rescore(folder: Path, progress: Progress) -> int:
    """Score a run folder again from its files alone; a suite folder case by case."""
    if (folder / "truth.jsonl").is_file():
        score_run(folder)
        progress.line(f"report: {folder / 'report.md'}")
        return 0
    runs = sorted(p.parent for p in folder.glob("*/truth.jsonl"))
    if not runs:
        progress.line(f"robotd sim --rescore: no truth.jsonl in {folder} or its folders")
        return 2
    for run in runs:
        score_run(run)
        progress.line(f"report: {run / 'report.md'}")
    if (folder / "suite.json").is_file():
        cases = {c.case_id: c for c in library()}
        known = [cases[r.name] for r in runs if r.name in cases]
        print(write_table(folder, "(rescored)", known, {}), end="")
    return 0
