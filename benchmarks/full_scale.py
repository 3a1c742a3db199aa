"""Full scale as a user runs it: ``dustdata simulate --preset uchile-full-scale``, then ``dustdata build``.

Runs each whole command in a fresh process and prints its wall time, CPU
seconds and peak RSS, children included. The build's pool workers fork from a
forkserver and Ray's from its raylet, so ``wait4`` sees neither: the process
tree is sampled (every ``--sample-s``) for the summed RSS of all its processes
(shared pages counted once per process, so an upper bound) and for each
process's CPU time (a process that lives less than one sample period is
missed). Then it prints what was built against the paper's Table 3: point
clouds, points per cloud and dust share per subset, pre-label precision and
recall, whether the local and Ray builds are byte-identical, and disk used.

Usage: .venv/bin/python benchmarks/full_scale.py WORK [--scale 1] [--seed 0] [--steps simulate,local,ray]
WORK is scratch: ``WORK/sim``, ``WORK/build-local`` and ``WORK/build-ray`` are created there.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

#: The paper's Table 3: point clouds, points and dust share (%) per subset.
TABLE_3 = {
    "interior-1": (1874, 72_741_326, 4.1),
    "interior-2": (1740, 71_225_483, 11.2),
    "exterior-1": (1529, 45_311_889, 3.2),
    "exterior-2": (1885, 75_820_483, 3.6),
    "caren": (7089, 234_929_532, 8.1),
}


@dataclass
class TreeSample:
    """What sampling a command's process tree saw."""

    peak_tree_rss: int = 0
    peak_process_rss: int = 0
    peak_processes: int = 0
    cpu_by_pid: dict[tuple[int, float], float] = field(default_factory=dict)

    def take(self, root: psutil.Process) -> None:
        """One sample of ``root`` and its descendants."""
        try:
            processes = [root, *root.children(recursive=True)]
        except psutil.Error:
            return
        total = 0
        for process in processes:
            try:
                with process.oneshot():
                    rss = process.memory_info().rss
                    times = process.cpu_times()
                    key = (process.pid, process.create_time())
            except psutil.Error:
                continue
            total += rss
            self.peak_process_rss = max(self.peak_process_rss, rss)
            self.cpu_by_pid[key] = times.user + times.system
        self.peak_tree_rss = max(self.peak_tree_rss, total)
        self.peak_processes = max(self.peak_processes, len(processes))


@dataclass(frozen=True)
class CommandRun:
    """One whole command: wall and CPU seconds, peak RSS (tree sum and largest process), its output."""

    wall_s: float
    cpu_s: float
    waited_cpu_s: float
    peak_tree_mib: float
    peak_process_mib: float
    processes: int
    stdout: str
    load: tuple[float, float, float]


def run_command(argv: list[str], log: Path, sample_s: float) -> CommandRun:
    """Run ``argv`` to completion with its output in ``log``, sampling its process tree."""
    sample = TreeSample()
    with log.open("w") as output:
        started = time.perf_counter()
        child = subprocess.Popen(argv, stdout=output, stderr=subprocess.STDOUT)
        root = psutil.Process(child.pid)
        done = threading.Event()

        def sampler() -> None:
            while not done.wait(sample_s):
                sample.take(root)

        thread = threading.Thread(target=sampler, daemon=True)
        thread.start()
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - started
        done.set()
        thread.join()
    code = os.waitstatus_to_exitcode(status)
    stdout = log.read_text(encoding="utf-8", errors="replace")
    if code != 0:
        raise SystemExit(f"{' '.join(argv[:5])} ... failed ({code}), see {log}:\n{stdout[-3000:]}")
    waited = usage.ru_utime + usage.ru_stime
    return CommandRun(
        wall_s=wall,
        cpu_s=max(sum(sample.cpu_by_pid.values()), waited),
        waited_cpu_s=waited,
        peak_tree_mib=max(sample.peak_tree_rss, usage.ru_maxrss * 1024) / 2**20,
        peak_process_mib=max(sample.peak_process_rss, usage.ru_maxrss * 1024) / 2**20,
        processes=sample.peak_processes,
        stdout=stdout,
        load=os.getloadavg(),
    )


def describe(name: str, run: CommandRun) -> str:
    """One line of figures for a command."""
    load = ", ".join(f"{value:.2f}" for value in run.load)
    return (
        f"{name:12s} wall {run.wall_s:8.1f} s  CPU {run.cpu_s:8.1f} s (waited-for {run.waited_cpu_s:.1f} s)  "
        f"peak RSS tree {run.peak_tree_mib:7.0f} MiB, largest process {run.peak_process_mib:6.0f} MiB "
        f"({run.processes} processes)  load after {load}"
    )


def disk_bytes(folder: Path) -> int:
    """Bytes of the files under ``folder``."""
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def built_figures(build: Path) -> str:
    """Point clouds, points, dust share and pre-label precision/recall per subset against Table 3."""
    manifest = json.loads((build / "manifest.json").read_text(encoding="utf-8"))
    header = (
        f"{'subset':11s} {'clouds':>6s} {'T3':>6s} {'pts/cloud':>9s} {'T3':>6s} "
        f"{'dust% pre':>9s} {'truth':>6s} {'T3':>5s} {'prec':>6s} {'recall':>6s}"
    )
    lines = [header]
    totals = [0, 0]
    for subset, (clouds, points, dust) in TABLE_3.items():
        mine = [entry for entry in manifest["recordings"] if entry["subset"] == subset]
        frames = sum(entry["frames"] for entry in mine)
        kept = sum(entry["points"] for entry in mine)
        labeled_dust = sum(entry["dust"] for entry in mine)
        true_positive = sum(entry["truth"]["true_positive"] for entry in mine)
        false_positive = sum(entry["truth"]["false_positive"] for entry in mine)
        false_negative = sum(entry["truth"]["false_negative"] for entry in mine)
        truth_dust = true_positive + false_negative
        totals[0] += frames
        totals[1] += kept
        lines.append(
            f"{subset:11s} {frames:6d} {clouds:6d} {kept / max(frames, 1):9.0f} {points / clouds:6.0f} "
            f"{100 * labeled_dust / max(kept, 1):9.2f} {100 * truth_dust / max(kept, 1):6.2f} {dust:5.1f} "
            f"{true_positive / max(true_positive + false_positive, 1):6.3f} {true_positive / max(truth_dust, 1):6.3f}"
        )
    lines.append(f"total: {totals[0]:,} point clouds, {totals[1]:,} points (Table 3: 14,117 and 500,028,713)")
    return "\n".join(lines)


def same_trees(left: Path, right: Path) -> list[str]:
    """Paths under ``left`` and ``right`` whose bytes differ or that only one of them has."""
    differ: list[str] = []
    comparison = filecmp.dircmp(left, right)
    stack = [(comparison, Path())]
    while stack:
        current, relative = stack.pop()
        differ += [str(relative / name) for name in current.left_only + current.right_only + current.funny_files]
        _, mismatch, errors = filecmp.cmpfiles(current.left, current.right, current.common_files, shallow=False)
        differ += [str(relative / name) for name in mismatch + errors]
        stack += [(sub, relative / name) for name, sub in current.subdirs.items()]
    return sorted(differ)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("work", type=Path)
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", default="simulate,local,ray")
    parser.add_argument("--sample-s", type=float, default=0.5)
    args = parser.parse_args()
    work: Path = args.work
    work.mkdir(parents=True, exist_ok=True)
    dustdata = [sys.executable, "-m", "dustdata"]
    sim = work / "sim"
    commands = {
        "simulate": [*dustdata, "simulate", str(sim), "--preset", "uchile-full-scale", "--seed", str(args.seed)]
        + (["--scale", f"{args.scale:g}"] if args.scale != 1.0 else []),
        "local": [*dustdata, "build", str(sim / "dataset.toml"), "--out", str(work / "build-local")],
        "ray": [*dustdata, "build", str(sim / "dataset.toml"), "--out", str(work / "build-ray"), "--executor", "ray"],
    }
    print(f"{os.cpu_count()} cores, load before {', '.join(f'{value:.2f}' for value in os.getloadavg())}", flush=True)
    for step in args.steps.split(","):
        run = run_command(commands[step], work / f"{step}.log", args.sample_s)
        print(describe(step, run), flush=True)
        print("\n".join(run.stdout.rstrip().splitlines()[-9:]), flush=True)
        out = sim if step == "simulate" else work / f"build-{step}"
        print(f"{step}: {disk_bytes(out) / 1e9:.2f} GB on disk in {out}", flush=True)
        if step != "simulate":
            print(built_figures(out), flush=True)
    if (work / "build-local").is_dir() and (work / "build-ray").is_dir():
        differ = same_trees(work / "build-local", work / "build-ray")
        verdict = "byte-identical" if not differ else f"{len(differ)} paths differ: {', '.join(differ[:10])}"
        print(f"local vs ray build: {verdict}", flush=True)


if __name__ == "__main__":
    main()
