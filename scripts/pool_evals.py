"""Per-seed and pooled held-out success of several runs, with Wilson 95% intervals.

Each --arm is LABEL=FILE[,FILE...] (a label without commas): evaluation JSONs (`eval_before.json`, `eval_after.json`,
`eval-<policy>-t<T>.json`), one per seed, all on the same held-out episodes. Prints one markdown
row per arm (every file's rate, then the pooled one) and, for each --pair A,B of labels, whether
the pooled intervals are separated and the smallest difference from A's pooled rate that B's
episodes could have shown separated (the design's detectable effect, in this sense). With
--per-task, a second table pools each task over the files (which tasks a change fixes): one
column per arm, then per --pair the change in points, marked where the intervals separate. E.g.
the default's SFT and RL policies on three seeds:

    .venv/bin/python scripts/pool_evals.py \
      --arm "SFT=runs/s0/eval_before.json,runs/s1/eval_before.json,runs/s2/eval_before.json" \
      --arm "RL=runs/s0/eval_after.json,runs/s1/eval_after.json,runs/s2/eval_after.json" \
      --pair SFT,RL [--per-task]
"""
import argparse
import json
import math
import pathlib
import sys

Z = 1.959963984540054  # the 97.5% normal quantile, as the trainer's run/eval.rs


def wilson(k, n):
    """The Wilson score interval of k successes in n trials (as `trainer::stats`)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + Z * Z / n
    centre = (p + Z * Z / (2 * n)) / denom
    half = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fmt(k, n):
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] ({k}/{n})"


def smallest_separated(k, n, m):
    """The smallest gain and the smallest loss (rates) from k/n that m trials could show with
    Wilson intervals separated from k/n's: (j/m - k/n) for the least j above, (k/n - j/m) for
    the greatest j below; None where no count of m trials separates."""
    lo, hi = wilson(k, n)
    up = next((j for j in range(m + 1) if wilson(j, m)[0] > hi), None)
    down = next((j for j in range(m, -1, -1) if wilson(j, m)[1] < lo), None)
    return (None if up is None else up / m - k / n, None if down is None else k / n - down / m)


def counts(path):
    try:
        overall = json.loads(pathlib.Path(path).read_text())["overall"]
        return int(overall["successes"]), int(overall["episodes"])
    except (OSError, KeyError, ValueError) as e:
        sys.exit(f"{path}: not an evaluation JSON with an `overall` table ({e})")


def task_counts(path):
    """{task: (successes, episodes)} of an evaluation JSON's `tasks` table, in its order."""
    try:
        tasks = json.loads(pathlib.Path(path).read_text())["tasks"]
        return {t: (int(c["successes"]), int(c["episodes"])) for t, c in tasks.items()}
    except (OSError, KeyError, ValueError, AttributeError) as e:
        sys.exit(f"{path}: not an evaluation JSON with a `tasks` table ({e})")


def separated(a, b):
    """Whether the Wilson intervals of the counts a = (k, n) and b do not overlap."""
    (la, ha), (lb, hb) = wilson(*a), wilson(*b)
    return ha < lb or hb < la


def per_task_table(arms, pairs):
    """Markdown lines: each task pooled over each arm's files, then each pair's change."""
    pooled = {}
    for label, files in arms.items():
        sums = {}
        for f in files:
            for task, (k, n) in task_counts(f).items():
                s = sums.setdefault(task, [0, 0])
                s[0] += k
                s[1] += n
        pooled[label] = sums
    tasks = list(dict.fromkeys(t for sums in pooled.values() for t in sums))
    lines = ["| task | " + " | ".join(arms) + "".join(f" | {a} → {b}" for a, b in pairs) + " |",
             "|---" * (1 + len(arms) + len(pairs)) + "|"]
    for task in tasks:
        cells = [fmt(*pooled[a][task]) if task in pooled[a] else "" for a in arms]
        for a, b in pairs:
            if task in pooled[a] and task in pooled[b]:
                ca, cb = pooled[a][task], pooled[b][task]
                diff = 100 * (cb[0] / cb[1] - ca[0] / ca[1])
                cells.append(f"{diff:+.1f}" + (" (separated)" if separated(ca, cb) else ""))
            else:
                cells.append("")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", action="append", required=True, metavar="LABEL=FILE[,FILE...]")
    ap.add_argument("--pair", action="append", default=[], metavar="A,B")
    ap.add_argument("--per-task", action="store_true", help="also a table of each task, pooled over the files")
    args = ap.parse_args()
    files_of = {}
    arms = {}
    for spec in args.arm:
        # The last '=': labels may hold one ("RL T=1"); file paths may not.
        label, sep, files = spec.rpartition("=")
        if not sep or not files:
            sys.exit(f"--arm {spec!r}: expected LABEL=FILE[,FILE...]")
        files_of[label] = files.split(",")
        arms[label] = [counts(f) for f in files_of[label]]
    width = max(len(v) for v in arms.values())
    print("| arm | " + " | ".join(f"file {i + 1}" for i in range(width)) + " | pooled |")
    print("|---" * (width + 2) + "|")
    for label, rows in arms.items():
        cells = [fmt(k, n) for k, n in rows] + [""] * (width - len(rows))
        k, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
        print(f"| {label} | " + " | ".join(cells) + f" | **{fmt(k, n)}** |")
    pairs = []
    for pair in args.pair:
        a, sep, b = pair.partition(",")
        if not sep or a not in arms or b not in arms:
            sys.exit(f"--pair {pair!r}: expected two --arm labels, A,B")
        pairs.append((a, b))
        total = {x: (sum(r[0] for r in arms[x]), sum(r[1] for r in arms[x])) for x in (a, b)}
        print(f"\n{a} vs {b}: pooled intervals {'separated' if separated(total[a], total[b]) else 'overlap'}")
        (ka, na), nb = total[a], total[b][1]
        gain, loss = smallest_separated(ka, na, nb)
        pts = lambda x: "none possible" if x is None else f"{100 * x:.1f} points"  # noqa: E731
        print(f"  separated from {a}'s {100 * ka / na:.1f}% with {nb} episodes: a gain of {pts(gain)}, "
              f"a loss of {pts(loss)}")
    if args.per_task:
        print()
        print("\n".join(per_task_table(files_of, pairs)))


if __name__ == "__main__":
    main()
