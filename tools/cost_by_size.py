#!/usr/bin/env python3
"""Cost by size and by thread count of a pipeline, from the CLI's own stage table (a measuring instrument, never
part of the tests).

Runs `volcano run FILE --set scene.spacing_m=S --max-steps N --threads T --quiet` for every spacing S and thread
count T, ROUNDS times, in an order that interleaves them (each round forwards, then backwards: A B C C B A), so
that a host whose speed drifts over minutes loads every case alike. Reads the lava count from `volcano check`
and each stage's ms a step from the run's table, frame stages left out, and prints one markdown table per thread
count (cost by size: microseconds per lava particle per step, the median of the rounds with their range, and the
ratio of the median to the first spacing's) and, with several thread counts, one per spacing (thread scaling:
ms a step and the speed-up over the first thread count). From each run's log (`volcano inspect`) it also
prints the work a step did by size (pairs per lava particle, heat's substeps, the solvers' iterations) and each
stage's cost per neighbour pair (heat's per pair and substep). Every run's state hash is checked against the other
rounds of its case (spacing and thread count): a case whose rounds differ is named (the same pipeline, seed and
thread count must give the same state).

  python3 tools/cost_by_size.py pipelines/lava_block_scale.toml --spacings 0.01 0.0064 0.0044 --rounds 3
  python3 tools/cost_by_size.py pipelines/lava_block_scale.toml --spacings 0.0044 --threads 1 2 4 8 16

Options: --binary (default target/release/volcano), --steps (30), --out (a scratch folder, default
/tmp/volcano_cost_by_size), --set KEY=VALUE (passed to every run and check).
"""

import argparse
import os
import re
import statistics
import subprocess
import sys

ROW = re.compile(r"^(\S+)\s+([0-9.]+)\s+([0-9.]+)%\s+([0-9.]+)\s+([0-9.]+)$")
# `volcano inspect`'s table of what the stages reported: stage, counter, mean, min, max, steps.
REPORTED = re.compile(r"^(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\d+)$")


def lava_count(binary, path, spacing, sets):
    args = [binary, "check", path, "--set", f"scene.spacing_m={spacing}"]
    for s in sets:
        args += ["--set", s]
    out = subprocess.run(args, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"volcano check failed at spacing {spacing}:\n{out.stdout}{out.stderr}")
    m = re.search(r"^lava: (\d+) particles", out.stdout, re.M)
    if not m:
        sys.exit(f"no lava count in volcano check's output at spacing {spacing}")
    return int(m.group(1))


def run(binary, path, spacing, threads, steps, out_dir, sets):
    args = [binary, "run", path, "--set", f"scene.spacing_m={spacing}", "--max-steps", str(steps), "--threads",
            str(threads), "--quiet", "--snapshot-every", "0", "--force", "--out", out_dir]
    for s in sets:
        args += ["--set", s]
    out = subprocess.run(args, capture_output=True, text=True)
    text = out.stdout + out.stderr
    if out.returncode != 0:
        sys.exit(f"run failed (spacing {spacing}, {threads} threads):\n{text[-3000:]}")
    stages, state = {}, None
    for line in text.splitlines():
        if line.startswith("state hash:"):
            state = line.split(":", 1)[1].strip()
        m = ROW.match(line.strip())
        if m and "(frame)" not in line:
            stages[m.group(1)] = float(m.group(4))
    if "all" not in stages:
        sys.exit(f"no stage table in the run's output (spacing {spacing}, {threads} threads)")
    return stages, state, reported(binary, os.path.join(out_dir, "run.mcap"))


def reported(binary, log):
    """The means a step of what the stages reported (`volcano inspect`), by (stage, counter)."""
    out = subprocess.run([binary, "inspect", log], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"volcano inspect {log} failed:\n{out.stdout}{out.stderr}")
    means, table = {}, False
    for line in out.stdout.splitlines():
        if line.startswith("stage") and "reported" in line:
            table = True
            continue
        m = REPORTED.match(line.strip()) if table else None
        if m:
            try:
                means[(m.group(1), m.group(2))] = float(m.group(3))
            except ValueError:
                pass
    return means


def threads_label(t):
    return f"{t} thread" if t == 1 else f"{t} threads"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pipeline")
    ap.add_argument("--spacings", nargs="+", required=True)
    ap.add_argument("--threads", nargs="+", type=int, default=[2])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--binary", default="target/release/volcano")
    ap.add_argument("--out", default="/tmp/volcano_cost_by_size")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    a = ap.parse_args()
    if a.rounds < 1 or a.steps < 1:
        sys.exit("--rounds and --steps must be at least 1")
    os.makedirs(a.out, exist_ok=True)
    counts = {s: lava_count(a.binary, a.pipeline, s, a.sets) for s in a.spacings}
    cases = [(s, t) for s in a.spacings for t in a.threads]
    order = []
    for r in range(a.rounds):
        order += cases if r % 2 == 0 else cases[::-1]
    results = {c: [] for c in cases}
    work = {}
    hashes = {}
    for k, (s, t) in enumerate(order):
        stages, state, means = run(a.binary, a.pipeline, s, t, a.steps, a.out, a.sets)
        results[(s, t)].append(stages)
        work.setdefault((s, t), means)
        hashes.setdefault((s, t), set()).add(state)
        print(f"[{k + 1}/{len(order)}] spacing {s}, {threads_label(t)}: {stages['all']:.1f} ms a step, state {state}",
              file=sys.stderr)
    for c, hs in hashes.items():
        if len(hs) > 1:
            print(f"WARNING: spacing {c[0]} on {c[1]} threads gave different states: {sorted(hs)}")
    names = [n for n in results[cases[0]][0] if n != "all"] + ["all"]

    def med(c, n):
        v = [r.get(n, 0.0) for r in results[c]]
        return statistics.median(v), min(v), max(v)

    for t in a.threads:
        print(f"\nCost by size, {threads_label(t)}, {a.steps} steps, {a.rounds} rounds: us per lava particle per step,"
              f" median (range), ratio to spacing {a.spacings[0]}\n")
        print("| stage | " + " | ".join(f"{s} m ({counts[s]:,} lava)" for s in a.spacings) + " |")
        print("| --- |" + " --- |" * len(a.spacings))
        for n in names:
            cells = []
            base = med((a.spacings[0], t), n)[0] * 1e3 / counts[a.spacings[0]]
            for s in a.spacings:
                m, lo, hi = (v * 1e3 / counts[s] for v in med((s, t), n))
                ratio = f", {m / base:.2f}x" if base > 0 and s != a.spacings[0] else ""
                cells.append(f"{m:.4f} ({lo:.4f}-{hi:.4f}){ratio}")
            print(f"| {n} | " + " | ".join(cells) + " |")
        per_pair(a, t, names, counts, work, med)
    if len(a.threads) > 1:
        for s in a.spacings:
            print(f"\nThread scaling at spacing {s} ({counts[s]:,} lava), {a.steps} steps: ms a step, median"
                  f" (speed-up over {threads_label(a.threads[0])})\n")
            print("| stage | " + " | ".join(threads_label(t) for t in a.threads) + " |")
            print("| --- |" + " --- |" * len(a.threads))
            for n in names:
                base = med((s, a.threads[0]), n)[0]
                cells = []
                for t in a.threads:
                    m = med((s, t), n)[0]
                    cells.append(f"{m:.1f}" + (f" ({base / m:.2f}x)" if m > 0 and t != a.threads[0] else ""))
                print(f"| {n} | " + " | ".join(cells) + " |")


# The work a step does, as the stages report it (the same in every round of a case: the runs are deterministic).
WORK = [("lava-lava pairs per lava particle", "neighbor_search", "pairs_lava_lava", True),
        ("lava-boundary pairs per lava particle", "neighbor_search", "pairs_lava_boundary", True),
        ("heat's explicit substeps a step", "heat", "explicit_substeps", False),
        ("PCISPH iterations a step", "pcisph", "iterations", False),
        ("DFSPH iterations a step", "dfsph", "iterations", False),
        ("viscosity CG iterations a step", "viscosity", "iterations", False)]


def per_pair(a, t, names, counts, work, med):
    """The work of a step by size, and each stage's cost per neighbour pair of the lists (heat's per pair and
    substep): what the cost per particle comes to once the block's share of surface (fewer neighbours) and the
    method's passes are taken out."""
    work = {s: work[(s, t)] for s in a.spacings}
    rows = [(label, [work[s].get((st, c)) for s in a.spacings], per) for label, st, c, per in WORK]
    rows = [r for r in rows if all(v is not None for v in r[1])]
    pairs = {s: work[s].get(("neighbor_search", "pairs")) for s in a.spacings}
    if not rows or any(v is None or v <= 0 for v in pairs.values()):
        return
    print(f"\nThe work a step, {a.steps} steps (means a step over them)\n")
    print("| | " + " | ".join(f"{s} m" for s in a.spacings) + " |")
    print("| --- |" + " --- |" * len(a.spacings))
    for label, vals, per in rows:
        cells = [f"{v / counts[s]:.2f}" if per else f"{v:.2f}" for v, s in zip(vals, a.spacings)]
        print(f"| {label} | " + " | ".join(cells) + " |")
    substeps = {s: work[s].get(("heat", "explicit_substeps")) or 1.0 for s in a.spacings}
    print(f"\nCost per neighbour pair, {threads_label(t)}: ns per pair of all lists per step (heat: per pair per"
          f" substep), median, ratio to spacing {a.spacings[0]}\n")
    print("| stage | " + " | ".join(f"{s} m" for s in a.spacings) + " |")
    print("| --- |" + " --- |" * len(a.spacings))
    for n in names:
        def cost(s):
            return med((s, t), n)[0] * 1e6 / pairs[s] / (substeps[s] if n == "heat" else 1.0)
        base = cost(a.spacings[0])
        cells = [f"{cost(s):.3f}" + (f", {cost(s) / base:.2f}x" if base > 0 and s != a.spacings[0] else "")
                 for s in a.spacings]
        print(f"| {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
