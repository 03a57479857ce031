"""Per-seed and pooled held-out success of several runs, with Wilson 95% intervals.

Each --arm is LABEL=FILE[,FILE...] (a label without commas): evaluation JSONs (`eval_before.json`, `eval_after.json`,
`eval-<policy>-t<T>.json`), one per seed, all on the same held-out episodes. Prints one markdown
row per arm (every file's rate, then the pooled one) and, for each --pair A,B of labels, whether
the pooled intervals are separated and the smallest difference from A's pooled rate that B's
episodes could have shown separated (the design's detectable effect, in this sense). E.g. the default's SFT and RL policies on three seeds:

    .venv/bin/python scripts/pool_evals.py \
      --arm "SFT=runs/s0/eval_before.json,runs/s1/eval_before.json,runs/s2/eval_before.json" \
      --arm "RL=runs/s0/eval_after.json,runs/s1/eval_after.json,runs/s2/eval_after.json" \
      --pair SFT,RL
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


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", action="append", required=True, metavar="LABEL=FILE[,FILE...]")
    ap.add_argument("--pair", action="append", default=[], metavar="A,B")
    args = ap.parse_args()
    arms = {}
    for spec in args.arm:
        # The last '=': labels may hold one ("RL T=1"); file paths may not.
        label, sep, files = spec.rpartition("=")
        if not sep or not files:
            sys.exit(f"--arm {spec!r}: expected LABEL=FILE[,FILE...]")
        arms[label] = [counts(f) for f in files.split(",")]
    width = max(len(v) for v in arms.values())
    print("| arm | " + " | ".join(f"file {i + 1}" for i in range(width)) + " | pooled |")
    print("|---" * (width + 2) + "|")
    for label, rows in arms.items():
        cells = [fmt(k, n) for k, n in rows] + [""] * (width - len(rows))
        k, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
        print(f"| {label} | " + " | ".join(cells) + f" | **{fmt(k, n)}** |")
    for pair in args.pair:
        a, sep, b = pair.partition(",")
        if not sep or a not in arms or b not in arms:
            sys.exit(f"--pair {pair!r}: expected two --arm labels, A,B")
        (la, ha), (lb, hb) = (wilson(sum(r[0] for r in arms[x]), sum(r[1] for r in arms[x])) for x in (a, b))
        separated = ha < lb or hb < la
        print(f"\n{a} vs {b}: pooled intervals {'separated' if separated else 'overlap'}")
        ka, na = sum(r[0] for r in arms[a]), sum(r[1] for r in arms[a])
        nb = sum(r[1] for r in arms[b])
        gain, loss = smallest_separated(ka, na, nb)
        pts = lambda x: "none possible" if x is None else f"{100 * x:.1f} points"  # noqa: E731
        print(f"  separated from {a}'s {100 * ka / na:.1f}% with {nb} episodes: a gain of {pts(gain)}, "
              f"a loss of {pts(loss)}")


if __name__ == "__main__":
    main()
