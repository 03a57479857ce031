"""How fast RL runs learn on their rollouts: per run, the env steps at which the rollout success
(the training layouts' first episodes, `metrics.jsonl`), averaged over a window of iterations,
first reaches a threshold, and that average over the first and the last window.

Each --arm is LABEL=DIR[,DIR...] (run folders, one per seed):

    .venv/bin/python scripts/steps_to_success.py --threshold 0.35 --window 10 \\
      --arm "sparse=runs/s0,runs/s1,runs/s2" --arm "dense=runs/d0,runs/d1,runs/d2"

Prints one markdown row per run and per arm (the arm: the mean over its runs of the steps, a
run that never reaches the threshold counted as not reaching it).
"""
import argparse
import json
import pathlib
import sys


def curve(run):
    path = pathlib.Path(run) / "metrics.jsonl"
    if not path.is_file():
        sys.exit(f"{path}: no such file (not a run folder?)")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        sys.exit(f"{path}: no iterations")
    return [(r["env_steps"], r["success_rate"]) for r in rows]


def summary(points, window, threshold):
    """(env steps when the window mean first reaches `threshold` or None, first and last window means)."""
    rates = [s for _, s in points]
    means = [sum(rates[i - window + 1:i + 1]) / window for i in range(window - 1, len(rates))]
    reached = next((points[i + window - 1][0] for i, m in enumerate(means) if m >= threshold), None)
    return reached, means[0], means[-1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arm", action="append", required=True, help="LABEL=DIR[,DIR...]")
    ap.add_argument("--threshold", type=float, default=0.35, help="rollout success to reach (0-1)")
    ap.add_argument("--window", type=int, default=10, help="iterations averaged")
    a = ap.parse_args(argv)
    print(f"| arm | run | env steps to {a.threshold:.0%} ({a.window}-iteration mean) | "
          f"first {a.window} iterations | last {a.window} |")
    print("|---|---|---|---|---|")
    for arm in a.arm:
        label, _, dirs = arm.partition("=")
        if not dirs:
            sys.exit(f"--arm {arm!r}: expected LABEL=DIR[,DIR...]")
        results = []
        for run in dirs.split(","):
            points = curve(run)
            if len(points) < a.window:
                sys.exit(f"{run}: {len(points)} iterations, fewer than the window of {a.window}")
            reached, first, last = summary(points, a.window, a.threshold)
            results.append((reached, first, last))
            steps = "not reached" if reached is None else f"{reached:,}"
            print(f"| {label} | {run} | {steps} | {first:.1%} | {last:.1%} |")
        got = [r for r, _, _ in results if r is not None]
        steps = (f"{sum(got) / len(got):,.0f} (mean of {len(got)} of {len(results)})" if got else "not reached")
        print(f"| **{label}** | {len(results)} runs | {steps} | "
              f"{sum(f for _, f, _ in results) / len(results):.1%} | {sum(l for _, _, l in results) / len(results):.1%} |")


if __name__ == "__main__":
    main()
