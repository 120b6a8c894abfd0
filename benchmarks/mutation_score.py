"""Mutation score of the world rules, sensing, network, neighbour rule, action selection and agent core.

A benchmark, not a CI check: it runs mutmut (3.8.1, `requirements.txt`) over the named modules
with the fast tests that exercise them, and prints per module the number of mutants, how many the
tests killed, how many survived and timed out, the score `(killed + timeout) / checked`, then every
surviving mutant as `file:line` with the mutated line.

mutmut copies the project into a `mutants/` folder and writes caches beside it, so this script
never runs it in the checkout: it copies the packages, tests, models and pytest.ini into a scratch
folder (default a fresh temporary one) and runs there, one module at a time, with one worker.
mutmut's own per-function test selection means each mutant runs only the tests that reach the
mutated function, stopping at the first failure.

    .venv/bin/python benchmarks/mutation_score.py [--modules collisions sensing ...]
        [--max-minutes 12] [--sample 60 --seed 0] [--rev HEAD] [--extra-tests test/test_mutants_*.py]
        [--layout old] [--workdir DIR] [--json FILE]

`--max-minutes` bounds each module's run: mutants not reached by then are counted as
"not checked" and left out of the score (mutmut runs the fastest-to-test mutants first, so a
cut-off run is biased towards those; `--sample` draws a uniform subset instead). The scratch copy
is `git archive REV` (default HEAD: a commit, so others' unfinished edits never enter a measurement);
`--extra-tests` adds test files from the checkout, which gives "before" and "after" on one commit.
`--rev 462f747 --layout old` measures the older tree, with its own module paths and tests.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent

# The fast tests of these modules (no test that starts ROS processes).
TESTS = [
    "test_collisions.py",
    "test_observation.py",
    "test_heuristic.py",
    "test_neighbours.py",
    "test_policy.py",
    "test_checkpoint.py",
    "test_network_oracle.py",
    "test_runner.py",
    "test_ros_core_sim.py",
    "test_action_selection.py",
    "test_torch_free_backends.py",
]

# module name -> source files, per layout ("old": the tree of commit 462f747).
LAYOUTS = {
    "current": {
        "collisions": ["sim_world/collisions.py"],
        "sensing": ["sim_world/sensing.py"],
        "network": ["dhc_ros/policy/network.py"],
        "action_selection": ["dhc_ros/policy/action_selection.py"],
        "core": ["dhc_ros/agent/core.py"],
    },
    "old": {
        "collisions": ["sim_world/collisions.py"],
        "sensing": ["sim_world/observation.py", "sim_world/heuristic.py", "dhc_ros/neighbours.py"],
        "network": ["dhc_ros/network.py"],
        "core": ["dhc_ros/agent_core.py"],
    },
}

COPY_ROOTS = ["sim_world", "dhc_ros", "dhc_msgs_py", "test", "models", "data", "pytest.ini", "setup.py", "setup.cfg"]
CATEGORIES = ("killed", "survived", "timeout", "other", "not checked")
STATUS = {1: "killed", 3: "killed", 0: "survived", 36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout"}
STATUS.update({255: "timeout", None: "not checked", 33: "no tests", 5: "no tests"})


def scratch_copy(rev: str, work: Path, files: list[str], tests: list[str], extra_tests: list[Path]) -> None:
    """Export commit `rev` into `work` (plus `extra_tests` from the checkout), write mutmut's section
    into the copy's setup.cfg. A commit, not the working tree: others' unfinished edits stay out."""
    top = subprocess.run(["git", "ls-tree", "--name-only", rev], cwd=ROOT, capture_output=True, text=True, check=True)
    roots = [r for r in COPY_ROOTS if r in top.stdout.split()]
    archive = subprocess.run(["git", "archive", rev, *roots], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(work)], input=archive.stdout, check=True)
    for t in extra_tests:
        shutil.copy2(t, work / "test" / t.name)
    tests = tests + [t.name for t in extra_tests]
    sources = sorted({f.split("/")[0] for f in files})
    extra = [n for n in ("dhc_msgs_py", "models", "data", "pytest.ini") if (work / n).exists()]
    tests_present = [f"test/{t}" for t in tests if (work / "test" / t).exists()]
    lines = [
        "",
        "[mutmut]",
        "source_paths=\n    " + "\n    ".join(sources),
        "only_mutate=\n    " + "\n    ".join(files),
        "also_copy=\n    " + "\n    ".join(extra),
        "pytest_add_cli_args_test_selection=\n    " + "\n    ".join(tests_present),
        "pytest_add_cli_args=\n    -p\n    no:cacheprovider",
        "use_git_change_detection=false",
        # A mutant is a timeout past 2 * multiplier * (its tests' time + 1 s) of CPU time; mutmut's default 15
        # lets a mutant that loops forever in `resolve` run for minutes. CPU time, so a loaded machine is no matter.
        "timeout_multiplier=4",
        "",
    ]
    with open(work / "setup.cfg", "a", encoding="utf-8") as f:
        f.write("\n".join(lines))


def env() -> dict[str, str]:
    e = dict(os.environ)
    e.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    e["PATH"] = f"{VENV_BIN}{os.pathsep}{e.get('PATH', '')}"
    return e


def run_mutmut(work: Path, names: list[str], seconds: float, log) -> bool:
    """`mutmut run --max-children 1 NAMES` in `work`; False if it was stopped at the time limit."""
    cmd = [str(VENV_BIN / "mutmut"), "run", "--max-children", "1", *names]
    with subprocess.Popen(
        cmd, cwd=work, env=env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    ) as proc:
        try:
            proc.wait(timeout=seconds)
            return True
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)  # mutmut stops its worker and saves
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return False


def load_results(work: Path, files: list[str]) -> dict[str, int | None]:
    """mutant name -> mutmut exit code (None: not checked), from the `.meta` files."""
    out: dict[str, int | None] = {}
    for f in files:
        meta = work / "mutants" / f"{f}.meta"
        if meta.exists():
            out.update(json.loads(meta.read_text())["exit_code_by_key"])
    return out


def status(code: int | None) -> str:
    s = STATUS.get(code, "other")
    return "other" if s == "no tests" else s


def generate(work: Path, log) -> None:
    """Create the mutants and test stats without testing any mutant (an unmatched name)."""
    run_mutmut(work, ["no.such.mutant__mutmut_0"], 900, log)


def function_start(source: str, func: str, cls: str | None) -> int:
    """First line (decorators included) of `cls.func` or of module-level `func`."""
    body = ast.parse(source).body
    if cls is not None:
        body = next(n.body for n in body if isinstance(n, ast.ClassDef) and n.name == cls)
    for n in body:
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.name == func:
            return min([n.lineno] + [d.lineno for d in n.decorator_list])
    return 1


def describe(work: Path, name: str, file: str) -> tuple[int, str]:
    """(line in the original file, 'old -> new') of one mutant, from `mutmut show`."""
    diff = subprocess.run(
        [str(VENV_BIN / "mutmut"), "show", name], cwd=work, env=env(), capture_output=True, text=True, check=False
    ).stdout.splitlines()
    tail = name.rsplit(".", maxsplit=1)[-1].rsplit("__mutmut_", 1)[0]
    parts = tail.split("ǁ")  # mutmut's mangling: xǁClassǁmethod or x_function
    cls, func = (parts[1], parts[2]) if len(parts) == 3 else (None, tail[2:])
    source = (work / file).read_text()
    start = function_start(source, func, cls)
    old = [ln[1:] for ln in diff if ln.startswith("-") and not ln.startswith("---")]
    new = [ln[1:] for ln in diff if ln.startswith("+") and not ln.startswith("+++")]
    # The diff is of the function alone (a method dedented): its hunk header and the context lines
    # before the first change give the line within the function.
    at = next((i for i, ln in enumerate(diff) if ln.startswith("@@")), None)
    line = start
    if at is not None and old:
        offset = int(re.match(r"@@ -(\d+)", diff[at]).group(1))
        body = diff[at + 1 :]
        context = next(i for i, ln in enumerate(body) if ln.startswith("-"))
        line = start + offset - 1 + context
        lines = source.splitlines()
        near = [i for i in range(line - 4, line + 3) if 0 <= i < len(lines) and lines[i].strip() == old[0].strip()]
        if near:
            line = min(near, key=lambda i: abs(i + 1 - line)) + 1
    text = f"{' / '.join(s.strip() for s in old)}  ->  {' / '.join(s.strip() for s in new)}"
    return line, text


def measure(work: Path, files: list[str], chosen: list[str], minutes: float, log) -> dict:
    """Run mutmut on `chosen` mutants of `files`; counts, survivors and whether it finished in time."""
    t0 = time.monotonic()
    finished = run_mutmut(work, chosen, minutes * 60, log)
    elapsed = time.monotonic() - t0
    wanted = set(chosen)
    codes = {k: v for k, v in load_results(work, files).items() if k in wanted}
    counts = {c: 0 for c in CATEGORIES}
    for v in codes.values():
        counts[status(v)] += 1
    survivors = []
    for k in sorted(codes):
        if status(codes[k]) == "survived":
            file = next(f for f in files if k.startswith(f[:-3].replace("/", ".") + "."))
            line, text = describe(work, k, file)
            survivors.append({"name": k, "file": file, "line": line, "mutation": text})
    survivors.sort(key=lambda s: (s["file"], s["line"]))
    return {**counts, "finished": finished, "seconds": round(elapsed), "survivors": survivors}


def measure_nothing() -> dict:
    return {**dict.fromkeys(CATEGORIES, 0), "finished": True, "seconds": 0, "survivors": []}


def merge(earlier: dict, rechecked: dict) -> dict:
    """An earlier run's counts with its survivors replaced by how they fared when tested again."""
    out = {**earlier, **rechecked, "tested": earlier["tested"], "mutants": earlier["mutants"]}
    for c in ("killed", "timeout", "other", "not checked"):
        out[c] = earlier[c] + rechecked[c]
    out["seconds"] = earlier["seconds"] + rechecked["seconds"]
    return out


def print_report(report: dict[str, dict]) -> None:
    print()
    print("| module | mutants | tested | killed | survived | timeout | other | not checked | score |")
    print("|---|---|---|---|---|---|---|---|---|")
    total = dict.fromkeys(("mutants", "tested", *CATEGORIES), 0)
    for m, r in [*report.items(), ("all", total)]:
        if m != "all":
            for key in total:
                total[key] += r[key]
        checked = r["killed"] + r["survived"] + r["timeout"]
        score = f"{100 * (r['killed'] + r['timeout']) / checked:.1f}%" if checked else "-"
        print(
            f"| {m} | {r['mutants']} | {r['tested']} | {r['killed']} | {r['survived']} | {r['timeout']} "
            f"| {r['other']} | {r['not checked']} | {score} |"
        )
    print("\nscore = (killed + timeout) / (killed + survived + timeout); other = no tests reach it / suspicious")
    print("\nSurviving mutants:")
    for r in report.values():
        for s in r["survivors"]:
            print(f"  {s['file']}:{s['line']}  {s['mutation']}   [{s['name']}]")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rev", default="HEAD", help="commit to measure (its sources and tests; default HEAD)")
    p.add_argument("--extra-tests", nargs="*", type=Path, default=[], help="test files of the checkout to add")
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="current", help="module paths of that commit")
    p.add_argument("--modules", nargs="+", help="modules to run, in order (default: all of the layout)")
    p.add_argument("--max-minutes", type=float, default=12.0, help="time limit of each module's mutmut run")
    p.add_argument("--sample", type=int, default=0, help="test only this many mutants per module, drawn uniformly")
    p.add_argument("--seed", type=int, default=0, help="seed of --sample")
    p.add_argument("--workdir", type=Path, help="scratch folder outside the checkout (default: a temporary one)")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument(
        "--recheck",
        type=Path,
        help="a --json of an earlier run: test only its survivors again (a killed mutant stays killed when tests "
        "are only added), and report its counts with those updated",
    )
    a = p.parse_args()

    layout = LAYOUTS[a.layout]
    modules = a.modules or list(layout)
    unknown = [m for m in modules if m not in layout]
    if unknown:
        p.error(f"unknown module(s) {unknown}; {a.layout} layout has {list(layout)}")
    if a.workdir is not None and a.workdir.resolve().is_relative_to(ROOT):
        p.error("--workdir must be outside the checkout")

    with contextlib.ExitStack() as stack:
        if a.workdir is None:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mutrun-")))
        else:
            work = a.workdir
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir(parents=True)
        scratch_copy(a.rev, work, [f for m in layout for f in layout[m]], TESTS, a.extra_tests)
        log = stack.enter_context(open(work / "mutmut.log", "a", encoding="utf-8"))
        t0 = time.monotonic()
        generate(work, log)
        print(f"mutants generated and tests traced in {time.monotonic() - t0:.0f} s ({work})", flush=True)
        report: dict[str, dict] = {}
        earlier = json.loads(a.recheck.read_text()) if a.recheck else {}
        for m in modules:
            names = sorted(load_results(work, layout[m]))
            chosen = names
            if a.sample and a.sample < len(names):
                chosen = sorted(random.Random(a.seed).sample(names, a.sample))
            if a.recheck:
                if m not in earlier:
                    continue
                chosen = [s["name"] for s in earlier[m]["survivors"]]
            r = measure(work, layout[m], chosen, a.max_minutes, log) if chosen else measure_nothing()
            report[m] = {"mutants": len(names), "tested": len(chosen), **r}
            if a.recheck:
                report[m] = merge(earlier[m], report[m])
            counts = {c: r[c] for c in CATEGORIES}
            print(f"{m}: {counts} in {r['seconds']} s{'' if r['finished'] else ' (time limit)'}", flush=True)
    print_report(report)
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
